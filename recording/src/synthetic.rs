//! Synthetic recordings of ideal braking responses, in the recording format, for the
//! replay tests and benchmark: a hold at omega_f, a linear brake to zero in dt (the
//! ideal controlled response of hop11), then a short standstill, sampled like the
//! device (tick indices, µs times) with optional dropped samples.
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::ops::Range;
use std::path::Path;

use mcap::records::MessageHeader;
use mcap::WriteOptions;

use crate::writer::ChunkCompression;

use crate::measurement::Settle;
use crate::{
    EventKindRecord, EventRecord, ExperimentEnd, ExperimentRecord, ExperimentStart, LinkRecord,
    Outcome, Phase, TelemetryRecord, SCHEMA_EVENT, SCHEMA_EXPERIMENT, SCHEMA_TELEMETRY,
    TOPIC_EVENTS, TOPIC_EXPERIMENT, TOPIC_TELEMETRY,
};

/// One synthetic experiment.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticExperiment {
    /// Experiment id.
    pub id: String,
    /// Slope, deg (`None`: not a hop).
    pub slope_deg: Option<f64>,
    /// Target distance, m.
    pub target_m: Option<f64>,
    /// Speed held and reached at brake start, rad/s.
    pub omega_f_rad_s: f64,
    /// Time for the linear brake to reach zero, s (0: stopped at the next tick).
    pub brake_time_s: f64,
    /// Hold time before the brake, s.
    pub hold_s: f64,
    /// Standstill recorded after the brake, s.
    pub tail_s: f64,
    /// Control period, s.
    pub sample_time_s: f64,
    /// Telemetry sample indices (relative to the experiment's first) not written.
    pub dropped: Vec<Range<u32>>,
    /// Motor current during the brake, A.
    pub brake_current_a: f32,
    /// How the hold ends: `Settled` writes a `settled` event at its end, `Timeout` a
    /// `settle_timeout` event, anything else neither (as recordings from before the
    /// `settle_timeout` event of a brake on the timeout).
    pub settle: Settle,
    /// The start record's `planned_brake_time_s`.
    pub planned_brake_time_s: Option<f64>,
}

impl SyntheticExperiment {
    /// An experiment at 2 kHz with a 0.1 s hold and a 0.05 s tail.
    pub fn new(id: &str, slope_deg: f64, target_m: f64, omega_f: f64, dt: f64) -> Self {
        Self {
            id: id.to_string(),
            slope_deg: Some(slope_deg),
            target_m: Some(target_m),
            omega_f_rad_s: omega_f,
            brake_time_s: dt,
            hold_s: 0.1,
            tail_s: 0.05,
            sample_time_s: 0.0005,
            dropped: Vec::new(),
            brake_current_a: -1.5,
            settle: Settle::Settled,
            planned_brake_time_s: None,
        }
    }

    /// Telemetry samples this experiment writes (before drops).
    pub fn samples(&self) -> u64 {
        let ticks = (self.hold_s + self.brake_time_s + self.tail_s) / self.sample_time_s;
        ticks.round() as u64 + 1
    }
}

/// Writes `experiments` one after the other into a recording at `path`, with zstd
/// chunks of `chunk_bytes` (as recorders before lz4 wrote them) and a flush after
/// each experiment (as the recorder does). Returns the telemetry samples written.
///
/// Errors: the file or the MCAP writer failed.
pub fn write_recording(
    path: &Path,
    experiments: &[SyntheticExperiment],
    chunk_bytes: u64,
) -> Result<u64, mcap::McapError> {
    write_recording_full(
        path,
        experiments,
        chunk_bytes,
        ChunkCompression::Zstd { level: 0 },
        None,
    )
}

/// [`write_recording`] with a [`crate::METADATA_RUN`] metadata record holding `run`
/// (the keys a recorder writes, or any others a test needs).
///
/// Errors: as [`write_recording`].
pub fn write_recording_with_run(
    path: &Path,
    experiments: &[SyntheticExperiment],
    chunk_bytes: u64,
    run: Option<&BTreeMap<String, String>>,
) -> Result<u64, mcap::McapError> {
    write_recording_full(
        path,
        experiments,
        chunk_bytes,
        ChunkCompression::Zstd { level: 0 },
        run,
    )
}

/// [`write_recording`] with chunks compressed by `compression`.
///
/// Errors: the file or the MCAP writer failed.
pub fn write_recording_with(
    path: &Path,
    experiments: &[SyntheticExperiment],
    chunk_bytes: u64,
    compression: ChunkCompression,
) -> Result<u64, mcap::McapError> {
    write_recording_full(path, experiments, chunk_bytes, compression, None)
}

/// The one writer behind the others: `compression` for the chunks, and an optional
/// run metadata record.
fn write_recording_full(
    path: &Path,
    experiments: &[SyntheticExperiment],
    chunk_bytes: u64,
    compression: ChunkCompression,
    run: Option<&BTreeMap<String, String>>,
) -> Result<u64, mcap::McapError> {
    let (compression, level) = compression.mcap();
    let file = BufWriter::new(File::create(path)?);
    let mut w = WriteOptions::new()
        .compression(compression)
        .compression_level(level)
        .compression_threads(0)
        .chunk_size(Some(chunk_bytes))
        .create(file)?;
    if let Some(run) = run {
        w.write_metadata(&mcap::records::Metadata {
            name: crate::METADATA_RUN.into(),
            metadata: run.clone(),
        })?;
    }
    let no_meta = BTreeMap::new();
    let channel = |w: &mut mcap::Writer<BufWriter<File>>, schema: &str, topic: &str| {
        let id = w.add_schema(schema, "jsonschema", br#"{"type":"object"}"#)?;
        w.add_channel(id, topic, "json", &no_meta)
    };
    let tel = channel(&mut w, SCHEMA_TELEMETRY, TOPIC_TELEMETRY)?;
    let evt = channel(&mut w, SCHEMA_EVENT, TOPIC_EVENTS)?;
    let exp = channel(&mut w, SCHEMA_EXPERIMENT, TOPIC_EXPERIMENT)?;
    let mut seq = 0u32;
    let mut put = |w: &mut mcap::Writer<BufWriter<File>>, ch: u16, t_us: u64, data: &[u8]| {
        seq = seq.wrapping_add(1);
        w.write_to_known_channel(
            &MessageHeader {
                channel_id: ch,
                sequence: seq,
                log_time: t_us * 1000,
                publish_time: t_us * 1000,
            },
            data,
        )
    };
    let mut index = 0u32;
    let mut time_us = 1_000_000u64;
    let mut written = 0u64;
    for e in experiments {
        let start = ExperimentRecord::Start(ExperimentStart {
            id: e.id.clone(),
            epoch_ns: 0,
            omega_target_rad_s: e.omega_f_rad_s,
            brake_time_s: (e.brake_time_s > 0.0).then_some(e.brake_time_s),
            planned_brake_time_s: e.planned_brake_time_s,
            ramp_rad_s2: 100.0,
            settle_tolerance_rad_s: 1.0,
            hold_s: e.hold_s,
            decimation: 1,
            sample_time_s: e.sample_time_s,
            slope_deg: e.slope_deg,
            target_m: e.target_m,
        });
        put(&mut w, exp, time_us, &json(&start))?;
        let step_us = (e.sample_time_s * 1e6).round() as u64;
        let n = e.samples();
        let hold_ticks = (e.hold_s / e.sample_time_s).round() as u64;
        let mut lost = 0u64;
        let mut recorded = 0u64;
        for k in 0..n {
            let t_brake = (k as f64 - hold_ticks as f64) * e.sample_time_s;
            let (phase, speed, current) = if k < hold_ticks {
                (Phase::Hold, e.omega_f_rad_s, 0.2)
            } else if k == hold_ticks || t_brake < e.brake_time_s {
                let v = if k == hold_ticks {
                    e.omega_f_rad_s
                } else {
                    e.omega_f_rad_s * (1.0 - t_brake / e.brake_time_s)
                };
                (Phase::Brake, v, e.brake_current_a)
            } else {
                (Phase::Stopping, 0.0, 0.0)
            };
            if k == hold_ticks {
                let settle = match e.settle {
                    Settle::Settled => Some(EventKindRecord::Settled {
                        speed_rad_s: e.omega_f_rad_s as f32,
                    }),
                    Settle::Timeout => Some(EventKindRecord::SettleTimeout {
                        speed_rad_s: e.omega_f_rad_s as f32,
                        waited_s: e.hold_s,
                    }),
                    Settle::TimeoutInferred | Settle::NoBrake => None,
                };
                if let Some(kind) = settle {
                    let index = if e.settle == Settle::Timeout {
                        0
                    } else {
                        index
                    };
                    let ev = EventRecord {
                        index,
                        time_us,
                        kind,
                    };
                    put(&mut w, evt, time_us, &json(&ev))?;
                }
                let ev = EventRecord {
                    index,
                    time_us,
                    kind: EventKindRecord::PhaseChange {
                        from: Phase::Hold,
                        to: Phase::Brake,
                    },
                };
                put(&mut w, evt, time_us, &json(&ev))?;
            }
            let rel = k as u32;
            if e.dropped.iter().any(|r| r.contains(&rel)) {
                lost += 1;
            } else {
                let reference = if phase == Phase::Hold {
                    e.omega_f_rad_s
                } else {
                    speed
                };
                let s = TelemetryRecord {
                    index,
                    time_us,
                    speed_rad_s: speed as f32,
                    current_a: current,
                    voltage_v: if phase == Phase::Brake { -24.0 } else { 1.0 },
                    reference_rad_s: reference as f32,
                    phase,
                };
                put(&mut w, tel, time_us, &json(&s))?;
                recorded += 1;
            }
            index = index.wrapping_add(1);
            time_us += step_us;
        }
        let end = ExperimentRecord::End(ExperimentEnd {
            id: e.id.clone(),
            outcome: Outcome::Completed,
            reason: None,
            samples: recorded,
            samples_lost: lost,
            host_link: LinkRecord::default(),
            device_link: None,
        });
        put(&mut w, exp, time_us, &json(&end))?;
        w.flush()?;
        written += recorded;
    }
    w.finish()?;
    let mut inner = w.into_inner();
    inner.flush()?;
    Ok(written)
}

fn json<T: serde::Serialize>(v: &T) -> Vec<u8> {
    serde_json::to_vec(v).expect("recording types always serialise")
}
