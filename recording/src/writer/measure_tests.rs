//! The recorder's measurement of what it writes is a reader's of the finished file,
//! and the checksum computed while writing is the file's.
use sha2::{Digest, Sha256};

use super::tests::info;
use super::*;
use crate::reader::read_recording_as;
use crate::{EventKindRecord, ExperimentEnd, ExperimentStart, Outcome, Phase};

fn start(id: &str) -> ExperimentRecord {
    ExperimentRecord::Start(ExperimentStart {
        id: id.into(),
        epoch_ns: 5,
        omega_target_rad_s: 80.3,
        brake_time_s: Some(0.1),
        planned_brake_time_s: Some(0.1234567890123),
        ramp_rad_s2: 2000.0,
        settle_tolerance_rad_s: 2.0,
        hold_s: 0.05,
        decimation: 1,
        sample_time_s: 0.0005,
        slope_deg: Some(10.0),
        target_m: Some(5.0 / 3.0),
    })
}

fn end(id: &str, outcome: Outcome) -> ExperimentRecord {
    ExperimentRecord::End(ExperimentEnd {
        id: id.into(),
        outcome,
        reason: (outcome == Outcome::Aborted).then(|| "device reset: boot".into()),
        samples: 10,
        samples_lost: 1,
        host_link: LinkRecord {
            bad_crc: 3,
            duplicates: 2,
            ..LinkRecord::default()
        },
        device_link: Some(LinkRecord::default()),
    })
}

/// A hold at `omega`, a linear brake over `n_brake` samples and a standstill, from
/// tick `first`; `odd` puts non-finite and edge values into some samples.
fn brake(first: u32, omega: f32, n_brake: u32, odd: bool) -> Vec<Sample> {
    let mut out = Vec::new();
    for k in 0..(200 + n_brake + 40) {
        let i = first + k;
        let (phase, speed) = if k < 200 {
            (Phase::Hold, omega + (k % 7) as f32 * 0.1 - 0.3)
        } else if k < 200 + n_brake {
            let f = (k - 200) as f32 / n_brake as f32;
            (Phase::Brake, omega * (1.0 - f))
        } else {
            (Phase::Idle, 0.0)
        };
        let mut s = Sample {
            index: i,
            time_us: u64::from(i) * 500,
            speed_rad_s: speed,
            current_a: if phase == Phase::Brake { -2.5 } else { 0.3 },
            voltage_v: 1.0 / 3.0,
            reference_rad_s: omega,
            phase,
        };
        if odd {
            match k % 97 {
                5 => s.speed_rad_s = f32::NAN,
                11 => s.voltage_v = f32::INFINITY,
                17 => s.current_a = -0.0,
                23 => s.reference_rad_s = f32::MIN_POSITIVE / 8.0,
                29 => s.current_a = f32::NEG_INFINITY,
                _ => {}
            }
        }
        out.push(s);
    }
    out
}

/// Every item a reader hands out of `path`, split, with its statistics.
fn read_back(path: &Path) -> Measured {
    let mut split = RecordingSplit::default();
    let stats = read_recording_as::<ReplaySample>(path, |item| split.item(item)).unwrap();
    let (experiments, orphan_samples) = split.finish();
    Measured {
        stats,
        experiments,
        orphan_samples,
    }
}

fn assert_same(measured: &Measured, path: &Path) {
    let read = read_back(path);
    assert_eq!(measured.stats, read.stats);
    assert_eq!(measured.orphan_samples, read.orphan_samples);
    assert_eq!(measured.experiments.len(), read.experiments.len());
    // `Debug` prints every float in its shortest round-trip form, so equal text is
    // equal values to the bit (NaN included, which `==` would refuse).
    assert_eq!(format!("{measured:?}"), format!("{read:?}"));
}

#[test]
fn what_the_recorder_measures_is_what_a_reader_of_the_file_reads() {
    let dir = tempfile::tempdir().unwrap();
    for (name, chunk_bytes, odd) in [("a", 4 << 20, false), ("b", 8 * 1024, true)] {
        let path = dir.path().join(format!("{name}.mcap"));
        let options = RecorderOptions {
            chunk_bytes,
            ..RecorderOptions::default()
        };
        let mut r = Recorder::create_with(&path, &info(), options).unwrap();
        r.measure();
        r.set_epoch(1_000);
        // Samples before any experiment are orphans.
        for s in brake(0, 10.0, 5, odd).iter().take(30) {
            r.telemetry(s).unwrap();
        }
        r.experiment(&start("e1"), 15_000).unwrap();
        let samples = brake(30, 80.0, 200, odd);
        for (k, s) in samples.iter().enumerate() {
            if k == 199 {
                r.event(&EventRecord {
                    index: s.index,
                    time_us: s.time_us,
                    kind: EventKindRecord::SettleTimeout {
                        speed_rad_s: 79.7,
                        waited_s: 0.1 + 0.2,
                    },
                })
                .unwrap();
                r.event(&EventRecord {
                    index: s.index,
                    time_us: s.time_us,
                    kind: EventKindRecord::PhaseChange {
                        from: Phase::Hold,
                        to: Phase::Brake,
                    },
                })
                .unwrap();
            }
            if k == 300 {
                r.event(&EventRecord {
                    index: s.index,
                    time_us: s.time_us,
                    kind: EventKindRecord::Fault {
                        code: "stall".into(),
                        value: 1.0e-3,
                    },
                })
                .unwrap();
            }
            r.telemetry(s).unwrap();
        }
        r.link(&LinkRecord {
            time_us: 300_000,
            bad_cobs: 4,
            ..LinkRecord::default()
        })
        .unwrap();
        r.experiment(&end("e1", Outcome::Completed), 300_000)
            .unwrap();
        // An aborted one, then one without an end record.
        r.experiment(&start("e2"), 310_000).unwrap();
        for s in brake(1000, 120.0, 150, odd) {
            r.telemetry(&s).unwrap();
        }
        r.experiment(&end("e2", Outcome::Aborted), 600_000).unwrap();
        r.experiment(&start("e3"), 610_000).unwrap();
        for s in brake(2000, 50.0, 100, odd) {
            r.telemetry(&s).unwrap();
        }
        let finished = r.finish_measured(RenameSync::Now).unwrap();
        assert_eq!(finished.path, path);
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(finished.bytes, bytes.len() as u64);
        let sha: [u8; 32] = Sha256::digest(&bytes).into();
        assert_eq!(finished.sha256, sha, "the SHA-256 of the file's bytes");
        let measured = finished.measured.expect("measured");
        assert_eq!(measured.experiments.len(), 3, "{name}");
        if !odd {
            assert_eq!(measured.orphan_samples, 30);
        }
        if odd {
            // The samples that did not decode are a gap in the brake window.
            assert!(measured.experiments[0].measurement.is_err(), "{name}");
            // The non-finite samples did not decode and are named as a reader does.
            assert!(measured.stats.undecodable > 0);
            let first = measured.stats.first_undecodable.as_deref().unwrap();
            assert!(first.starts_with("/telemetry message 5: "), "{first}");
        } else {
            assert!(measured.experiments[0].measurement.is_ok(), "{name}");
            assert_eq!(measured.stats.undecodable, 0);
        }
        assert_same(&measured, &path);
    }
}

#[test]
fn a_recorder_not_measured_or_measured_too_late_hands_back_no_measurement() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.mcap");
    let r = Recorder::create(&path, &info()).unwrap();
    let f = r.finish_measured(RenameSync::Now).unwrap();
    assert!(f.measured.is_none());
    let sha: [u8; 32] = Sha256::digest(std::fs::read(&path).unwrap()).into();
    assert_eq!(f.sha256, sha);

    let path = dir.path().join("y.mcap");
    let mut r = Recorder::create(&path, &info()).unwrap();
    r.experiment(&start("e"), 0).unwrap();
    // The start record would be missing from the measurement.
    r.measure();
    r.telemetry(&brake(0, 1.0, 1, false)[0]).unwrap();
    assert!(r
        .finish_measured(RenameSync::Now)
        .unwrap()
        .measured
        .is_none());
}

#[test]
fn an_empty_measured_recording_reads_back_empty() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.mcap");
    let mut r = Recorder::create(&path, &info()).unwrap();
    r.measure();
    let measured = r
        .finish_measured(RenameSync::Now)
        .unwrap()
        .measured
        .unwrap();
    assert!(measured.experiments.is_empty());
    assert_eq!(measured.stats.messages, 0);
    assert_same(&measured, &path);
}

mod finite_samples {
    use super::*;
    use proptest::prelude::*;

    fn finite_f32() -> impl Strategy<Value = f32> {
        prop_oneof![
            any::<f32>().prop_filter("finite", |v| v.is_finite()),
            Just(-0.0f32),
            Just(f32::MIN_POSITIVE),
            Just(f32::MIN_POSITIVE / 3.0),
            Just(f32::MAX),
            -1e3f32..1e3,
        ]
    }

    proptest! {
        /// The measurement takes a finite sample as it is, without parsing what it
        /// wrote: the reader's parse of those bytes gives the same bits.
        #[test]
        fn a_finite_sample_parses_back_to_its_own_bits(
            index in any::<u32>(), time_us in any::<u64>(),
            s in finite_f32(), i in finite_f32(), v in finite_f32(), r in finite_f32(),
            phase in prop_oneof![Just(Phase::Idle), Just(Phase::SpinUp), Just(Phase::Hold),
                Just(Phase::Brake), Just(Phase::Stopping), Just(Phase::Fault)],
        ) {
            let sample = Sample { index, time_us, speed_rad_s: s, current_a: i, voltage_v: v,
                reference_rad_s: r, phase };
            let mut bytes = Vec::new();
            write_telemetry(&mut bytes, &TelemetryRecord::from(&sample));
            let parsed = <ReplaySample as crate::telemetry_json::TelemetryDecode>::decode(&bytes)
                .unwrap();
            let direct = ReplaySample::from(&sample);
            prop_assert_eq!(parsed.index, direct.index);
            prop_assert_eq!(parsed.time_us, direct.time_us);
            prop_assert_eq!(parsed.speed_rad_s.to_bits(), direct.speed_rad_s.to_bits());
            prop_assert_eq!(parsed.current_a.to_bits(), direct.current_a.to_bits());
            prop_assert_eq!(parsed.reference_rad_s.to_bits(), direct.reference_rad_s.to_bits());
            prop_assert_eq!(parsed.phase, direct.phase);
        }
    }
}

#[test]
fn a_rename_left_to_the_caller_is_done_and_its_folder_synced_apart() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.mcap");
    let mut r = Recorder::create(&path, &info()).unwrap();
    r.telemetry(&brake(0, 1.0, 1, false)[0]).unwrap();
    let f = r.finish_measured(RenameSync::Caller).unwrap();
    assert_eq!(f.path, path);
    assert!(path.is_file() && !partial_path(&path).exists());
    sync_folder(dir.path()).unwrap();
    let e = sync_folder(&dir.path().join("missing")).unwrap_err();
    assert_eq!(e.kind(), std::io::ErrorKind::NotFound);
}
