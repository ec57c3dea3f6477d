//! The recorder's own cost: telemetry samples written per second on one core and
//! bytes per sample on disk, for each chunk compression and size, next to the
//! recorder of earlier versions, and what reading each file back costs.
//!
//! The samples are those of the committed recording (`recordings/*.mcap`, a real
//! brake on the mock), repeated with advancing indices and times until there are
//! `SAMPLES` of them, so the numbers compress as a recording's do. Each
//! configuration writes them into one file on a RAM-backed folder when one exists
//! (`/dev/shm`), flushed once per experiment's worth of samples as the experiment
//! does, then reads it back with replay's reader.
//!
//! - `before`: what the recorder of earlier versions did, reproduced call for call:
//!   every sample through `serde_json::to_writer`, zstd at its default level in 1 MiB
//!   chunks;
//! - `mcap crate writer`: the recorder before it wrote its MCAP records itself, call
//!   for call: its JSON writer, the `mcap` crate's writer fed each message, lz4 in
//!   4 MiB chunks;
//! - the others: [`Recorder`] with its own JSON writer and the options named.
//!
//! Rounds interleave the configurations; each figure is the median of the rounds
//! and each ratio is against `before` (a shared machine slows some rounds down).
//! Run: `cargo bench -p hopbench-recording --bench recorder`.
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::Instant;

use hopbench_protocol::Sample;
use hopbench_recording::reader::{read_recording, read_recording_as, RecordItem};
use hopbench_recording::telemetry_json::{write_telemetry, ReplaySample};
use hopbench_recording::writer::{ChunkCompression, Recorder, RecorderOptions, RecordingInfo};
use hopbench_recording::{RunMetadata, TelemetryRecord, TOPIC_TELEMETRY};

const SAMPLES: usize = 400_000;
const ROUNDS: usize = 5;
/// Samples between flushes: about one experiment of the paper campaign.
const FLUSH_EVERY: usize = 4000;

fn samples() -> Vec<Sample> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../recordings");
    let file = std::fs::read_dir(&dir)
        .expect("recordings/")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.extension().is_some_and(|e| e == "mcap"))
        .expect("a committed recording");
    let mut one = Vec::new();
    read_recording(&file, |item| {
        if let RecordItem::Telemetry(t) = item {
            one.push(Sample {
                index: t.index,
                time_us: t.time_us,
                speed_rad_s: t.speed_rad_s,
                current_a: t.current_a,
                voltage_v: t.voltage_v,
                reference_rad_s: t.reference_rad_s,
                phase: t.phase,
            });
        }
    })
    .expect("read the committed recording");
    assert!(!one.is_empty());
    let span = one.len() as u32;
    (0..SAMPLES)
        .map(|k| {
            let mut s = one[k % one.len()];
            let lap = (k / one.len()) as u32;
            s.index = s.index.wrapping_add(lap * span);
            s.time_us += u64::from(lap * span) * 500;
            s
        })
        .collect()
}

fn info() -> RecordingInfo {
    RecordingInfo {
        run: RunMetadata {
            host_version: "bench".into(),
            firmware_version: "bench".into(),
            build_id: "bench".into(),
            device_id: "00".into(),
            protocol_version: "3".into(),
            schema_fingerprint: "0x00000000".into(),
            controller: "{}".into(),
            controller_kind: "state-feedback".into(),
            controller_gains: "{}".into(),
        },
        robot_toml: String::new(),
    }
}

/// How a configuration writes.
#[derive(Clone, Copy)]
enum How {
    /// Through the `mcap` crate's writer: serde_json or this crate's JSON writer,
    /// the compression and the chunk size given.
    McapCrate {
        serde: bool,
        compression: mcap::Compression,
        chunk_bytes: u64,
    },
    /// [`Recorder`] with these options.
    Recorder(RecorderOptions),
}

/// A recorder of earlier versions: every message through the `mcap` crate's writer.
fn write_mcap_crate(
    path: &Path,
    samples: &[Sample],
    serde: bool,
    compression: mcap::Compression,
    chunk_bytes: u64,
) {
    let file = BufWriter::with_capacity(256 * 1024, File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new()
        .compression(Some(compression))
        .compression_threads(0)
        .chunk_size(Some(chunk_bytes))
        .profile("")
        .create(file)
        .unwrap();
    let sid = w
        .add_schema("hopbench.Telemetry", "jsonschema", b"{}")
        .unwrap();
    let ch = w
        .add_channel(sid, TOPIC_TELEMETRY, "json", &BTreeMap::new())
        .unwrap();
    let mut buf = Vec::with_capacity(512);
    for (k, s) in samples.iter().enumerate() {
        buf.clear();
        if serde {
            serde_json::to_writer(&mut buf, &TelemetryRecord::from(s)).unwrap();
        } else {
            write_telemetry(&mut buf, &TelemetryRecord::from(s));
        }
        let t = s.time_us * 1000;
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: k as u32,
            log_time: t,
            publish_time: t,
        };
        w.write_to_known_channel(&header, &buf).unwrap();
        if (k + 1) % FLUSH_EVERY == 0 {
            w.flush().unwrap();
        }
    }
    w.finish().unwrap();
}

fn write_with(path: &Path, samples: &[Sample], options: RecorderOptions) {
    let mut r = Recorder::create_with(path, &info(), options).unwrap();
    for (k, s) in samples.iter().enumerate() {
        r.telemetry(s).unwrap();
        if (k + 1) % FLUSH_EVERY == 0 {
            r.flush().unwrap();
        }
    }
    r.finish().unwrap();
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let samples = samples();
    let shm = Path::new("/dev/shm");
    let dir = if shm.is_dir() {
        tempfile::tempdir_in(shm).unwrap()
    } else {
        tempfile::tempdir().unwrap()
    };
    let mib = 1024 * 1024;
    let opts = |compression, chunk_bytes| {
        How::Recorder(RecorderOptions {
            compression,
            chunk_bytes,
        })
    };
    let configs: Vec<(&str, How)> = vec![
        (
            "before: serde_json, zstd 3, 1 MiB",
            How::McapCrate {
                serde: true,
                compression: mcap::Compression::Zstd,
                chunk_bytes: mib,
            },
        ),
        (
            "mcap crate writer, lz4 0, 4 MiB",
            How::McapCrate {
                serde: false,
                compression: mcap::Compression::Lz4,
                chunk_bytes: 4 * mib,
            },
        ),
        (
            "zstd 1, 1 MiB",
            opts(ChunkCompression::Zstd { level: 1 }, mib),
        ),
        (
            "zstd 3, 1 MiB",
            opts(ChunkCompression::Zstd { level: 3 }, mib),
        ),
        (
            "zstd 1, 4 MiB",
            opts(ChunkCompression::Zstd { level: 1 }, 4 * mib),
        ),
        (
            "lz4 0, 256 KiB",
            opts(ChunkCompression::Lz4 { level: 0 }, mib / 4),
        ),
        (
            "lz4 0, 1 MiB",
            opts(ChunkCompression::Lz4 { level: 0 }, mib),
        ),
        (
            "lz4 0, 4 MiB",
            opts(ChunkCompression::Lz4 { level: 0 }, 4 * mib),
        ),
        (
            "lz4 4, 1 MiB",
            opts(ChunkCompression::Lz4 { level: 4 }, mib),
        ),
        ("none, 1 MiB", opts(ChunkCompression::None, mib)),
        ("default", How::Recorder(RecorderOptions::default())),
    ];
    let n = configs.len();
    let (mut write_s, mut read_s) = (vec![Vec::new(); n], vec![Vec::new(); n]);
    let mut bytes = vec![0u64; n];
    for _ in 0..ROUNDS {
        for (k, (_, options)) in configs.iter().enumerate() {
            let path: PathBuf = dir.path().join(format!("c{k}.mcap"));
            let t = Instant::now();
            match *options {
                How::McapCrate {
                    serde,
                    compression,
                    chunk_bytes,
                } => write_mcap_crate(&path, &samples, serde, compression, chunk_bytes),
                How::Recorder(o) => write_with(&path, &samples, o),
            }
            write_s[k].push(t.elapsed().as_secs_f64());
            bytes[k] = std::fs::metadata(&path).unwrap().len();
            let t = Instant::now();
            let mut read = 0usize;
            read_recording_as::<ReplaySample>(&path, |item| {
                if let RecordItem::Telemetry(_) = item {
                    read += 1;
                }
            })
            .unwrap();
            read_s[k].push(t.elapsed().as_secs_f64());
            assert_eq!(read, samples.len(), "{}", configs[k].0);
            std::fs::remove_file(&path).unwrap();
        }
    }
    let m = samples.len() as f64 / 1e6;
    let base_w = median(&mut write_s[0].clone());
    let base_r = median(&mut read_s[0].clone());
    println!(
        "recorder: {} samples, median of {ROUNDS} interleaved rounds, one core; ratios against `before`",
        samples.len()
    );
    println!(
        "{:<36} {:>14} {:>8} {:>12} {:>14} {:>8}",
        "configuration", "write M/s", "ratio", "bytes/sample", "read M/s", "ratio"
    );
    for (k, (name, _)) in configs.iter().enumerate() {
        let w = median(&mut write_s[k]);
        let r = median(&mut read_s[k]);
        println!(
            "{name:<36} {:>14.2} {:>7.2}x {:>12.1} {:>14.2} {:>7.2}x",
            m / w,
            base_w / w,
            bytes[k] as f64 / samples.len() as f64,
            m / r,
            base_r / r
        );
    }
}
