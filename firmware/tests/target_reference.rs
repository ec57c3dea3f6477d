//! The host's run of the target scenarios (`firmware/qemu/src/scenario.rs`, the code
//! the emulated Cortex-M0 runs): every scenario passes here too, and the experiment
//! on the target's f32 motor model matches the host test bench's f64 model within the
//! stated tolerances. With `HOPBENCH_TARGET_REFERENCE=FILE` it writes the f64 bench's
//! trace, the reference `firmware/qemu/run.sh` checks the emulated run against.
mod common;
#[path = "../qemu/src/scenario.rs"]
#[allow(dead_code)]
mod scenario;

use std::fmt::Write as _;

use hopbench_firmware::DeviceParams;
use scenario::{MotorF32, Options, Plant, Run, Unmetered};

/// The host test bench's f64 motor (`common::Plant`) behind the scenarios' trait.
struct BenchPlant(common::Plant);

impl Plant for BenchPlant {
    fn drive(&mut self, enabled: bool, volts: f32) {
        self.0.enabled = enabled;
        self.0.volts = volts as f64;
    }
    fn advance(&mut self) {
        self.0.advance();
    }
    fn count(&self) -> i32 {
        let c = (self.0.angle * self.0.cpr / (2.0 * std::f64::consts::PI)).floor() as i64;
        c as i32
    }
    fn current_a(&self) -> f32 {
        self.0.current as f32
    }
    fn omega(&self) -> f32 {
        self.0.omega as f32
    }
    fn set_omega(&mut self, omega: f32) {
        self.0.omega = omega as f64;
    }
    fn lock(&mut self, locked: bool) {
        self.0.locked = locked;
    }
}

fn f32_run() -> Box<Run<MotorF32>> {
    let p = DeviceParams::mkr1000_default();
    Box::new(Run::new(MotorF32::new(p.sample_time_s(), p.counts_per_rev)))
}

fn experiment_trace<P: Plant>(run: &mut Run<P>, tag: &str) -> String {
    let mut trace = String::new();
    let outcome = scenario::experiment(
        run,
        &Options::default(),
        &mut Unmetered,
        tag,
        &mut trace,
        &mut |_, _, _| {},
    );
    assert_eq!(outcome, Ok(()), "{tag}");
    trace
}

#[test]
fn every_target_scenario_passes_on_the_host() {
    for which in 0..scenario::TRIPS.len() {
        let mut run = f32_run();
        let r = scenario::trip(&mut run, which, &mut Unmetered);
        assert_eq!(r, Ok(()), "{}", scenario::TRIPS[which]);
    }
    assert_eq!(scenario::watchdog(&mut f32_run(), &mut Unmetered), Ok(()));
    let r = scenario::reverse_motion(&mut f32_run(), &mut Unmetered);
    assert_eq!(r, Ok(()), "reverse_motion");
    let mut bytes = Box::new([0u8; scenario::BURST_MAX]);
    let r = scenario::link_burst(&mut f32_run(), &mut Unmetered, &mut bytes);
    assert_eq!(r, Ok(()));
    let mut frame = [0u8; hopbench_protocol::MAX_FRAME_LEN];
    assert_eq!(scenario::telemetry_encode(&mut frame), Ok(()));
}

#[test]
fn the_broken_gain_fails_the_experiment() {
    let mut run = f32_run();
    let mut sink = String::new();
    let opts = Options { broken_gain: true };
    let r = scenario::experiment(
        &mut run,
        &opts,
        &mut Unmetered,
        "X",
        &mut sink,
        &mut |_, _, _| {},
    );
    assert!(r.is_err(), "a wrong-signed speed gain went unnoticed");
}

#[test]
fn the_f32_motor_matches_the_bench_zoh() {
    let (phi, gamma) = scenario::zoh(0.5e-3);
    let (phi64, gamma64) = common::zoh(0.5e-3);
    for i in 0..2 {
        for j in 0..2 {
            let rel = (phi[i][j] as f64 - phi64[i][j]).abs() / phi64[i][j].abs();
            assert!(rel < 1e-5, "phi {i}{j}: {} vs {}", phi[i][j], phi64[i][j]);
        }
        let rel = (gamma[i] as f64 - gamma64[i]).abs() / gamma64[i].abs();
        assert!(rel < 1e-5, "gamma {i}: {} vs {}", gamma[i], gamma64[i]);
    }
}

struct Line {
    tick: u32,
    kind: String,
    rest: Vec<String>,
}

fn parse(trace: &str) -> Vec<Line> {
    trace
        .lines()
        .map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            Line {
                kind: f[1].to_string(),
                tick: f[2].parse().unwrap(),
                rest: f[3..].iter().map(|s| s.to_string()).collect(),
            }
        })
        .collect()
}

/// The largest differences between two traces (omega, speed, volts); events must be
/// the same, each within its tolerance in ticks.
fn compare(a: &str, b: &str) -> (f32, f32, f32) {
    let (a, b) = (parse(a), parse(b));
    let (ta, tb): (Vec<_>, Vec<_>) = (
        a.iter().filter(|l| l.kind == "T").collect(),
        b.iter().filter(|l| l.kind == "T").collect(),
    );
    // The runs end 20 ticks after Idle, which may differ by the event tolerance.
    assert!(ta.len().abs_diff(tb.len()) <= 1, "trace lengths");
    let mut max = [0.0f32; 3];
    for (x, y) in ta.iter().zip(&tb) {
        assert_eq!(x.tick, y.tick);
        // Phases may differ within the event tolerance; the events are compared below.
        for (k, m) in max.iter_mut().enumerate() {
            let (u, v): (f32, f32) = (
                x.rest[k + 1].parse().unwrap(),
                y.rest[k + 1].parse().unwrap(),
            );
            *m = m.max((u - v).abs());
        }
    }
    let (ea, eb): (Vec<_>, Vec<_>) = (
        a.iter().filter(|l| l.kind == "E").collect(),
        b.iter().filter(|l| l.kind == "E").collect(),
    );
    assert_eq!(ea.len(), eb.len(), "event counts");
    for (x, y) in ea.iter().zip(&eb) {
        assert_eq!(x.rest, y.rest, "event order");
        let tol: u32 = x.rest[0].parse().unwrap();
        let dt = x.tick.abs_diff(y.tick);
        println!(
            "event {:?} at {} and {}: {dt} ticks apart, {tol} allowed",
            &x.rest[1..],
            x.tick,
            y.tick
        );
        assert!(
            dt <= tol,
            "event {:?}: {} vs {}",
            &x.rest[1..],
            x.tick,
            y.tick
        );
    }
    (max[0], max[1], max[2])
}

#[test]
fn the_f32_experiment_matches_the_f64_bench_within_the_tolerances() {
    let p = DeviceParams::mkr1000_default();
    let reference = experiment_trace(&mut Run::new(BenchPlant(common::Plant::new(&p))), "R");
    let host = experiment_trace(&mut f32_run(), "H");
    if let Some(path) = std::env::var_os("HOPBENCH_TARGET_REFERENCE") {
        let mut out = String::new();
        writeln!(
            out,
            "TOL {} {} {}",
            scenario::TOL_OMEGA,
            scenario::TOL_SPEED,
            scenario::TOL_VOLTS,
        )
        .unwrap();
        out.push_str(&reference);
        out.push_str(&host);
        std::fs::write(path, out).unwrap();
    }
    let (dw, ds, dv) = compare(&reference, &host);
    println!("f32 vs f64: omega {dw}, speed {ds}, volts {dv}");
    assert!(dw <= scenario::TOL_OMEGA, "omega differs by {dw}");
    assert!(ds <= scenario::TOL_SPEED, "speed differs by {ds}");
    assert!(dv <= scenario::TOL_VOLTS, "volts differ by {dv}");
}
