//! Replay throughput against a bare MCAP message iteration on the same files.
//!
//! Generates a campaign of synthetic recordings (one JSON telemetry sample per
//! message, chunks compressed as the recorder compresses them: lz4 by default), then
//! measures, side by side:
//! - `bare_iteration`: the bare MCAP iteration (`mcap::sans_io::LinearReader` opening
//!   the chunks itself, chunk CRCs checked), every message visited, no payload decoded
//!   (replay opens and checks each chunk itself before using it);
//! - `bare_message_reader`: the crate's `mcap::io::MessageReader` (copies each
//!   message out), no payload decoded;
//! - `replay_1_core`: `replay::score_paths` with one worker thread;
//! - `replay_2_cores`: `replay::score_paths` with two worker threads.
//!
//! Throughput is reported in telemetry samples per second (criterion's elements/s).
//! Before the criterion groups, interleaved rounds of the three print their medians
//! and ratios (replay against the bare iteration, two threads against one), less
//! disturbed by other jobs on a shared machine, first for the recorder's lz4 files
//! and then for zstd files as earlier recorders wrote them.
//! Run: `cargo bench -p hopbench-bench --bench replay`.
use std::path::PathBuf;
use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use hopbench_bench::replay::{score_paths, ReplayOptions};
use hopbench_recording::reader;
use hopbench_recording::synthetic::{write_recording_with, SyntheticExperiment};
use hopbench_recording::writer::{ChunkCompression, RecorderOptions};

const FILES: usize = 8;
const EXPERIMENTS_PER_FILE: usize = 20;

fn campaign(dir: &std::path::Path, compression: ChunkCompression) -> (Vec<PathBuf>, u64) {
    let mut paths = Vec::new();
    let mut samples = 0;
    for f in 0..FILES {
        let exps: Vec<SyntheticExperiment> = (0..EXPERIMENTS_PER_FILE)
            .map(|k| {
                let mut e = SyntheticExperiment::new(
                    &format!("f{f}_e{k}"),
                    10.0,
                    50.0,
                    250.0 + k as f64,
                    0.8,
                );
                e.hold_s = 2.0;
                e.tail_s = 0.2;
                e
            })
            .collect();
        let path = dir.join(format!("run{f:02}-{}.mcap", compression.name()));
        samples += write_recording_with(
            &path,
            &exps,
            RecorderOptions::default().chunk_bytes,
            compression,
        )
        .expect("write synthetic recording");
        paths.push(path);
    }
    (paths, samples)
}

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let (paths, samples) = campaign(dir.path(), RecorderOptions::default().compression);
    interleaved("recorder's compression", &paths, samples);
    let (zstd, _) = campaign(dir.path(), ChunkCompression::Zstd { level: 0 });
    interleaved("zstd, as earlier recorders", &zstd, samples);
    let mut g = c.benchmark_group("replay");
    g.sample_size(10);
    g.throughput(Throughput::Elements(samples));
    g.bench_function("bare_iteration", |b| {
        b.iter(|| {
            let n: u64 = paths
                .iter()
                .map(|p| reader::count_messages(p).expect("read"))
                .sum();
            assert!(n >= samples);
        })
    });
    g.bench_function("bare_message_reader", |b| {
        b.iter(|| {
            let n: u64 = paths
                .iter()
                .map(|p| reader::count_messages_with_message_reader(p).expect("read"))
                .sum();
            assert!(n >= samples);
        })
    });
    for threads in [1usize, 2] {
        let options = ReplayOptions {
            threads: Some(threads),
            ..ReplayOptions::default()
        };
        g.bench_function(format!("replay_{threads}_cores"), |b| {
            b.iter(|| {
                let report = score_paths(&paths, &options).expect("replay");
                assert_eq!(report.telemetry_samples(), samples);
            })
        });
    }
    g.finish();
}

/// Median of `ROUNDS` runs of each variant, the variants interleaved round by round:
/// on a shared machine other jobs slow some runs down, and alike for each variant.
fn interleaved(what: &str, paths: &[PathBuf], samples: u64) {
    const ROUNDS: usize = 9;
    let one = ReplayOptions {
        threads: Some(1),
        ..ReplayOptions::default()
    };
    let two = ReplayOptions {
        threads: Some(2),
        ..ReplayOptions::default()
    };
    let mut runs = [Vec::new(), Vec::new(), Vec::new()];
    for _ in 0..ROUNDS {
        let t = Instant::now();
        let n: u64 = paths
            .iter()
            .map(|p| reader::count_messages(p).expect("read"))
            .sum();
        assert!(n >= samples);
        runs[0].push(t.elapsed().as_secs_f64());
        for (k, o) in [(1, &one), (2, &two)] {
            let t = Instant::now();
            let r = score_paths(paths, o).expect("replay");
            assert_eq!(r.telemetry_samples(), samples);
            runs[k].push(t.elapsed().as_secs_f64());
        }
    }
    let best = runs.map(|mut v| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    });
    let rate = |t: f64| samples as f64 / t / 1e6;
    println!(
        "{what}: interleaved median of {ROUNDS}, {samples} samples in {} files: bare iteration {:.2} M/s, \
         replay 1 core {:.2} M/s ({:.2} of bare), replay 2 cores {:.2} M/s ({:.2}x 1 core)",
        paths.len(),
        rate(best[0]),
        rate(best[1]),
        best[0] / best[1],
        rate(best[2]),
        best[1] / best[2],
    );
}

criterion_group!(benches, bench);
criterion_main!(benches);
