//! Synthetic recordings for the identification's unit tests: the ZOH motor model under
//! a simple speed controller (idle, spin-up, hold, brake by inversion, idle), with
//! seeded Gaussian noise and quantization on the measurements and the voltage.
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use hopbench_model::motor::MotorModel;
use hopbench_model::params::MotorParams;
use hopbench_recording::schema::Phase;

use super::{Dataset, Series};

/// Measurement noise and quantization.
#[derive(Debug, Clone, Copy)]
pub struct Noise {
    pub speed_sigma: f64,
    pub speed_quantum: f64,
    pub current_sigma: f64,
    pub current_quantum: f64,
    pub voltage_quantum: f64,
}

impl Noise {
    pub fn none() -> Noise {
        Noise {
            speed_sigma: 0.0,
            speed_quantum: 0.0,
            current_sigma: 0.0,
            current_quantum: 0.0,
            voltage_quantum: 0.0,
        }
    }

    /// Of the order of the bench's encoder, ACS712 and PWM.
    pub fn bench() -> Noise {
        Noise {
            speed_sigma: 0.3,
            speed_quantum: 0.1,
            current_sigma: 0.01,
            current_quantum: 0.0044,
            voltage_quantum: 24.0 / 1000.0,
        }
    }
}

/// A motor unlike the paper's, so that nothing can pass by returning the default.
pub fn paper_like() -> MotorParams {
    MotorParams {
        inertia_kg_m2: 4.1e-5,
        friction_n_m_s: 3.0e-5,
        emf_constant_v_s_rad: 0.055,
        inductance_h: 6.0e-3,
        resistance_ohm: 9.5,
    }
}

fn q(v: f64, quantum: f64) -> f64 {
    if quantum > 0.0 {
        (v / quantum).round() * quantum
    } else {
        v
    }
}

/// One synthetic experiment at step `ts` with motor `m`.
pub fn synth(m: &MotorParams, ts: f64, noise: Noise, seed: u64) -> Dataset {
    let model = MotorModel::new(*m);
    let d = model.discretize(ts).unwrap();
    let dc = model.steady_speed_rad_s(1.0);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let nw = Normal::new(0.0, noise.speed_sigma.max(1e-300)).unwrap();
    let ni = Normal::new(0.0, noise.current_sigma.max(1e-300)).unwrap();
    let (target, ramp, supply) = (300.0, 1500.0, 24.0);
    let steps = |s: f64| (s / ts).round() as usize;
    let (idle, spin, hold) = (steps(0.02), steps(target / ramp), steps(0.3));
    let mut x = nalgebra::Vector2::new(0.0, 0.0);
    let mut series = Series {
        source: format!("synthetic-{seed}"),
        time_us: vec![],
        voltage_v: vec![],
        current_a: vec![],
        speed_rad_s: vec![],
        phase: vec![],
        step_s: ts,
        speed_estimate: super::SpeedEstimate::INSTANT,
        current_limit_a: None,
        damage: Vec::new(),
    };
    let mut braking_done_at = None;
    let mut k = 0usize;
    loop {
        let w = q(x[0] + nw.sample(&mut rng), noise.speed_quantum);
        let i = q(x[1] + ni.sample(&mut rng), noise.current_quantum);
        let (phase, u) = if k < idle {
            (Phase::Idle, 0.0)
        } else if k < idle + spin + hold {
            let r = (ramp * (k - idle) as f64 * ts).min(target);
            let phase = if k < idle + spin {
                Phase::SpinUp
            } else {
                Phase::Hold
            };
            (phase, r / dc + 0.2 * (r - w))
        } else if braking_done_at.is_none() {
            if w < 2.0 {
                braking_done_at = Some(k);
                (Phase::Idle, 0.0)
            } else {
                (Phase::Brake, -supply)
            }
        } else {
            (Phase::Idle, 0.0)
        };
        let u = q(u.clamp(-supply, supply), noise.voltage_quantum);
        series.time_us.push((k as f64 * ts * 1e6).round() as u64);
        series.speed_rad_s.push(w);
        series.current_a.push(i);
        series.voltage_v.push(u);
        series.phase.push(phase);
        x = if phase == Phase::Idle {
            // Outputs off: open winding, coasting.
            nalgebra::Vector2::new(x[0] * (-m.friction_n_m_s / m.inertia_kg_m2 * ts).exp(), 0.0)
        } else {
            d.phi * x + d.gamma * u
        };
        k += 1;
        if braking_done_at.is_some_and(|b| k > b + steps(0.05)) || k > steps(5.0) {
            break;
        }
    }
    Dataset {
        series: vec![series],
    }
}

/// The mock's plant with noise and quantization on (encoder counts through the
/// firmware's window estimator, current-sensor noise and ADC steps, PWM steps) and
/// without the effects dC10 does not model (Coulomb friction, sensor offset).
pub fn mock_plant_params() -> hopbench_sim::MockParams {
    hopbench_sim::MockParams {
        coulomb_friction_n_m: 0.0,
        static_friction_n_m: 0.0,
        current_offset_a: 0.0,
        ..hopbench_sim::MockParams::default()
    }
}

/// One experiment on the mock's plant with a supply limited to `current_limit_a`:
/// idle, spin-up under a speed controller on the firmware's speed estimate, hold,
/// brake at -24 V, idle; recorded as the firmware records (f32 values, commanded
/// voltage, estimated speed).
pub fn mock_run(
    m: &MotorParams,
    mock: hopbench_sim::MockParams,
    target: f64,
    current_limit_a: f64,
) -> Dataset {
    use hopbench_firmware::estimator::SpeedEstimator;
    use hopbench_sim::Plant;
    let mut bench = hopbench_model::params::Params::default_paper().bench;
    bench.supply_current_limit_a = current_limit_a;
    let ts = bench.sample_time_s;
    let mut plant = Plant::new(*m, bench, mock, ts).unwrap();
    let mut est = SpeedEstimator::new(mock.counts_per_rev, ts as f32);
    let dc = MotorModel::new(*m).steady_speed_rad_s(1.0);
    let steps = |s: f64| (s / ts).round() as usize;
    let (idle, spin, hold) = (steps(0.02), steps(target / 1500.0), steps(0.3));
    let mut series = Series {
        source: format!("mock-seed-{}", mock.seed),
        time_us: vec![],
        voltage_v: vec![],
        current_a: vec![],
        speed_rad_s: vec![],
        phase: vec![],
        step_s: ts,
        speed_estimate: super::SpeedEstimate::firmware(1),
        current_limit_a: None,
        damage: Vec::new(),
    };
    let mut stop_at = None;
    for k in 0..steps(5.0) {
        let w = est.update(plant.encoder_count()).speed_rad_s as f64;
        let i = plant.sense_current_a() as f32 as f64;
        let (phase, u) = if k < idle {
            (Phase::Idle, 0.0)
        } else if k < idle + spin + hold {
            let r = (1500.0 * (k - idle) as f64 * ts).min(target);
            let ph = if k < idle + spin {
                Phase::SpinUp
            } else {
                Phase::Hold
            };
            (ph, r / dc + 0.2 * (r - w))
        } else if stop_at.is_none() && w > 5.0 {
            (Phase::Brake, -24.0)
        } else {
            stop_at.get_or_insert(k);
            (Phase::Idle, 0.0)
        };
        let u = (u.clamp(-24.0, 24.0) as f32) as f64;
        series.time_us.push((k as f64 * ts * 1e6).round() as u64);
        series.speed_rad_s.push(w);
        series.current_a.push(i);
        series.voltage_v.push(u);
        series.phase.push(phase);
        plant.set_enabled(phase != Phase::Idle);
        plant.set_voltage(u);
        plant.step();
        if stop_at.is_some_and(|s| k > s + steps(0.05)) {
            break;
        }
    }
    Dataset {
        series: vec![series],
    }
}
