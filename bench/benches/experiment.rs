//! Throughput of one braking experiment on the mock running flat out, layer by
//! layer, side by side:
//! - `mock_ticks`: the firmware and the plant alone (`MockDevice::tick`), the same
//!   number of ticks as one experiment, output discarded: the ceiling;
//! - `mock_session`: the mock in process, the session and `run_experiment`, the
//!   recorder writing to a file on a RAM-backed temp dir when one exists;
//! - `mock_session_2_parallel`: two experiments on two sessions at once (the
//!   campaign runner's two cores).
//!
//! Throughput is in telemetry samples (one per 0.5 ms tick, decimation 1), so
//! samples/s divided by 2000 is the ratio of simulated device time to wall time.
//! Before the criterion groups, interleaved rounds of the three print their medians
//! and each one's ratio against the ceiling (`mock_ticks`, one core), less disturbed
//! by other jobs on a shared machine than separate groups.
//! Run: `cargo bench -p hopbench-bench --bench experiment`.
use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use hopbench_bench::experiment::{run_experiment, BrakeMode, ExperimentSpec};
use hopbench_bench::link::session::{Session, SessionOptions};
use hopbench_model::experiment::{device_config, ControllerSpec};
use hopbench_model::params::Params;
use hopbench_recording::writer::{Recorder, RecordingInfo};
use hopbench_sim::{spawn_in_process, MockDevice, MockOptions};
use tokio_util::sync::CancellationToken;

fn spec() -> ExperimentSpec {
    ExperimentSpec::new("bench", 350.0, BrakeMode::Ramp { time_s: 0.5 })
}

fn scratch() -> tempfile::TempDir {
    let shm = std::path::Path::new("/dev/shm");
    if shm.is_dir() {
        tempfile::tempdir_in(shm).unwrap()
    } else {
        tempfile::tempdir().unwrap()
    }
}

/// Runs one experiment end to end and returns the samples recorded.
async fn one(params: &Params, dir: &std::path::Path, n: usize) -> u64 {
    let stop = CancellationToken::new();
    let (stream, _task) = spawn_in_process(params, MockOptions::default(), stop.clone()).unwrap();
    let mut s = Session::connect(stream, SessionOptions::default())
        .await
        .unwrap();
    let cfg = device_config(params, &ControllerSpec::DEFAULT, &s.info().facts(), 1).unwrap();
    s.configure(cfg).await.unwrap();
    let info = RecordingInfo {
        run: s.run_metadata(),
        robot_toml: params.to_toml_string(),
    };
    let mut rec = Recorder::create(&dir.join(format!("e{n}.mcap")), &info).unwrap();
    let out = run_experiment(&mut s, &spec(), &mut rec, &CancellationToken::new())
        .await
        .unwrap();
    rec.finish().unwrap();
    stop.cancel();
    assert_eq!(out.samples_lost, 0);
    out.samples
}

/// The firmware and the plant alone for `samples` ticks: the ceiling.
fn ticks(params: &Params, samples: u64) -> u64 {
    let mut m = MockDevice::new(params, MockOptions::default()).unwrap();
    for _ in 0..samples {
        m.tick();
        m.output().clear();
    }
    m.time_us()
}

/// Two experiments at once on the runtime's two threads.
fn two(rt: &tokio::runtime::Runtime, params: &Params, dir: &std::path::Path) -> u64 {
    rt.block_on(async {
        let (a, b) = tokio::join!(
            tokio::spawn({
                let (p, d) = (params.clone(), dir.to_path_buf());
                async move { one(&p, &d, 2).await }
            }),
            tokio::spawn({
                let (p, d) = (params.clone(), dir.to_path_buf());
                async move { one(&p, &d, 3).await }
            })
        );
        a.unwrap() + b.unwrap()
    })
}

/// Medians of interleaved rounds of the three, with their ratios to the ceiling.
fn interleaved(params: &Params, dir: &std::path::Path, rt: &tokio::runtime::Runtime, samples: u64) {
    const ROUNDS: usize = 15;
    let mut t = [Vec::new(), Vec::new(), Vec::new()];
    for _ in 0..ROUNDS {
        let s = Instant::now();
        std::hint::black_box(ticks(params, samples));
        t[0].push(s.elapsed().as_secs_f64());
        let s = Instant::now();
        assert_eq!(rt.block_on(one(params, dir, 1)), samples);
        t[1].push(s.elapsed().as_secs_f64());
        let s = Instant::now();
        assert_eq!(two(rt, params, dir), 2 * samples);
        t[2].push(s.elapsed().as_secs_f64());
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let [a, b, c] = &mut t;
    let (ceiling, session, pair) = (
        samples as f64 / med(a),
        samples as f64 / med(b),
        2.0 * samples as f64 / med(c),
    );
    println!(
        "interleaved median of {ROUNDS}, {samples} samples: mock_ticks {:.2} M/s ({:.0}x real \
         time); mock_session {:.2} M/s ({:.0}x, {:.2} of the ceiling); \
         mock_session_2_parallel {:.2} M/s ({:.0}x, {:.2} of the ceiling, {:.2}x one session)",
        ceiling / 1e6,
        ceiling / 2000.0,
        session / 1e6,
        session / 2000.0,
        session / ceiling,
        pair / 1e6,
        pair / 2000.0,
        pair / ceiling,
        pair / session,
    );
}

fn benches(c: &mut Criterion) {
    let params = Params::default_paper();
    let dir = scratch();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let samples = rt.block_on(one(&params, dir.path(), 0));
    eprintln!(
        "one experiment: {samples} samples ({:.3} s of device time)",
        samples as f64 / 2000.0
    );

    interleaved(&params, dir.path(), &rt, samples);

    let mut g = c.benchmark_group("experiment");
    // Few samples: the measurement time is criterion's (`--measurement-time`).
    g.sample_size(10);
    g.throughput(Throughput::Elements(samples));
    g.bench_function("mock_ticks", |b| b.iter(|| ticks(&params, samples)));
    g.bench_function("mock_session", |b| {
        b.iter(|| rt.block_on(one(&params, dir.path(), 1)))
    });
    g.throughput(Throughput::Elements(2 * samples));
    g.bench_function("mock_session_2_parallel", |b| {
        b.iter(|| two(&rt, &params, dir.path()))
    });
    g.finish();
}

criterion_group!(group, benches);
criterion_main!(group);
