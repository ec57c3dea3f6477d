//! The simulated bench hardware: DC motor with flywheel, BTS7960 bridge on a
//! current-limited supply, optical encoder and ACS712 current sensor.
//!
//! The motor is the model of dC10 with the robot file's parameters, extended by the
//! shaft angle and by Coulomb (plus Stribeck) friction: state `x = [theta, omega, i]`,
//!
//! ```text
//! theta' = omega
//! omega' = (K i - b omega - tau_f) / J
//! i'     = (v - R i - K omega) / L
//! ```
//!
//! It is integrated with the exact zero-order-hold discretization of the linear part
//! over each of `substeps` substeps per control period, the friction torque `tau_f`
//! and the bridge voltage `v` being held over a substep. Friction sticks the shaft at
//! zero speed while the motor torque is below the breakaway torque. The supply is a
//! constant-current source at its limit: when the winding current would exceed it,
//! the supply voltage sags so the current stays at the limit (the current is held and
//! the speed follows exactly). Without integral action in the controller, the
//! Coulomb friction leaves a constant steady-state speed deficit, which makes low
//! speeds under-track their reference, as the paper's bench did below about 150 rad/s.
use nalgebra::{SMatrix, SVector};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use hopbench_model::params::{BenchParams, MotorParams};

pub use hopbench_model::mock::{MockParams, MockParamsError};

/// Why a plant could not be built.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PlantError {
    /// A `[mock]` field is out of its range.
    #[error(transparent)]
    Mock(#[from] MockParamsError),
    /// The current-sensor noise has no normal distribution.
    #[error("[mock] current_noise_a = {value}: {source}")]
    Noise {
        /// The standard deviation.
        value: f64,
        /// What the distribution said.
        source: rand_distr::NormalError,
    },
}

type M3 = SMatrix<f64, 3, 3>;
type M32 = SMatrix<f64, 3, 2>;
type V3 = SVector<f64, 3>;

/// The simulated motor, bridge and sensors.
#[derive(Debug, Clone)]
pub struct Plant {
    motor: MotorParams,
    mock: MockParams,
    supply_v: f64,
    current_limit_a: f64,
    /// Exact ZOH of the linear model over one substep.
    phi: M3,
    gamma: M32,
    /// Speed decay over one substep when the current is held at the limit.
    hold_decay: f64,
    /// Speed beyond which the Stribeck term no longer changes the friction torque in
    /// f64 ([`stribeck_cutoff`]): above it [`Plant::friction`] skips its `exp`.
    stribeck_cutoff_rad_s: f64,
    substep_s: f64,
    x: V3,
    stuck: bool,
    voltage_cmd: f64,
    enabled: bool,
    applied_v: f64,
    pwm_levels: f64,
    rng: ChaCha8Rng,
    noise: Normal<f64>,
}

impl Plant {
    /// A plant at rest with the given parameters; `sample_time_s` is the control
    /// period (each [`Plant::step`] advances it).
    pub fn new(
        motor: MotorParams,
        bench: BenchParams,
        mock: MockParams,
        sample_time_s: f64,
    ) -> Result<Self, PlantError> {
        mock.validate()?;
        let h = sample_time_s / mock.substeps as f64;
        let (j, b, k, l, r) = (
            motor.inertia_kg_m2,
            motor.friction_n_m_s,
            motor.emf_constant_v_s_rad,
            motor.inductance_h,
            motor.resistance_ohm,
        );
        // Augmented matrix [[A, B], [0, 0]] * h; its exponential holds Phi and Gamma.
        let mut aug = SMatrix::<f64, 5, 5>::zeros();
        aug[(0, 1)] = 1.0;
        aug[(1, 1)] = -b / j;
        aug[(1, 2)] = k / j;
        aug[(2, 1)] = -k / l;
        aug[(2, 2)] = -r / l;
        aug[(2, 3)] = 1.0 / l; // voltage input
        aug[(1, 4)] = -1.0 / j; // friction torque input
        let e = (aug * h).exp();
        let phi = e.fixed_view::<3, 3>(0, 0).into_owned();
        let gamma = e.fixed_view::<3, 2>(0, 3).into_owned();
        let noise = Normal::new(0.0, mock.current_noise_a).map_err(|source| PlantError::Noise {
            value: mock.current_noise_a,
            source,
        })?;
        use rand::SeedableRng;
        Ok(Self {
            motor,
            mock,
            supply_v: bench.supply_voltage_v,
            current_limit_a: bench.supply_current_limit_a,
            phi,
            gamma,
            hold_decay: (-b / j * h).exp(),
            stribeck_cutoff_rad_s: stribeck_cutoff(&mock),
            substep_s: h,
            x: V3::zeros(),
            stuck: true,
            voltage_cmd: 0.0,
            enabled: false,
            applied_v: 0.0,
            pwm_levels: mock.pwm_steps as f64,
            rng: ChaCha8Rng::seed_from_u64(mock.seed),
            noise,
        })
    }

    /// Commands the bridge voltage (the firmware's `set_voltage`).
    pub fn set_voltage(&mut self, volts: f64) {
        self.voltage_cmd = if volts.is_finite() { volts } else { 0.0 };
    }

    /// Enables or disables the bridge (disabled: outputs off, the motor coasts).
    pub fn set_enabled(&mut self, enabled: bool) {
        self.enabled = enabled;
    }

    /// The bridge's average output voltage after saturation and PWM quantization.
    fn bridge_voltage(&self) -> f64 {
        if !self.enabled {
            return 0.0;
        }
        let duty = (self.voltage_cmd.abs() / self.supply_v).min(1.0);
        let q = (duty * self.pwm_levels).round() / self.pwm_levels;
        q * self.supply_v * self.voltage_cmd.signum()
    }

    /// Friction torque opposing the motion (or the breakaway check when stuck): the
    /// Stribeck curve [`stribeck_friction`], whose `exp` is skipped where it cannot
    /// change the result (beyond the precomputed cutoff speed: the same bits).
    fn friction(&self, omega: f64) -> f64 {
        if omega.abs() > self.stribeck_cutoff_rad_s {
            return self.mock.coulomb_friction_n_m * omega.signum();
        }
        stribeck_friction(&self.mock, omega)
    }

    /// Advances one control period.
    pub fn step(&mut self) {
        self.applied_v = self.bridge_voltage();
        for _ in 0..self.mock.substeps {
            self.substep();
        }
    }

    fn substep(&mut self) {
        let k = self.motor.emf_constant_v_s_rad;
        if !self.enabled {
            // Bridge off: the winding current freewheels out within microseconds
            // (L/R is below a millisecond); only friction acts on the shaft.
            self.x[2] = 0.0;
        }
        let omega = self.x[1];
        let motor_torque = k * self.x[2];
        if self.stuck {
            if motor_torque.abs() < self.mock.static_friction_n_m {
                // Held by static friction: the current evolves with omega = 0.
                let u = nalgebra::Vector2::new(self.applied_v, motor_torque);
                let next = self.phi * self.x + self.gamma * u;
                self.x[2] = if self.enabled { next[2] } else { 0.0 };
                self.x[1] = 0.0;
                self.clamp_current_at_rest();
                return;
            }
            self.stuck = false;
        }
        let tau_f = if omega == 0.0 {
            self.friction(motor_torque.signum()) // breaking away in the torque's direction
        } else {
            self.friction(omega)
        };
        let u = nalgebra::Vector2::new(self.applied_v, tau_f);
        let mut next = self.phi * self.x + self.gamma * u;
        if !self.enabled {
            next[2] = 0.0;
        }
        if next[2].abs() > self.current_limit_a {
            // Supply in constant-current mode: the current is held at the limit and
            // the speed follows exactly under the constant torque.
            let i = self.current_limit_a * next[2].signum();
            let (j, b) = (self.motor.inertia_kg_m2, self.motor.friction_n_m_s);
            let drive = k * i - tau_f;
            let w = if b > 0.0 {
                omega * self.hold_decay + drive / b * (1.0 - self.hold_decay)
            } else {
                omega + drive / j * self.substep_s
            };
            next[0] = self.x[0] + 0.5 * (omega + w) * self.substep_s;
            next[1] = w;
            next[2] = i;
        }
        // Friction cannot reverse the motion: crossing zero, the shaft stops there
        // unless the motor torque overcomes the breakaway torque.
        if omega != 0.0
            && next[1].signum() != omega.signum()
            && (k * next[2]).abs() < self.mock.static_friction_n_m
        {
            next[1] = 0.0;
            self.stuck = true;
        }
        self.x = next;
    }

    fn clamp_current_at_rest(&mut self) {
        if self.x[2].abs() > self.current_limit_a {
            self.x[2] = self.current_limit_a * self.x[2].signum();
        }
    }

    /// Flywheel speed, rad/s (true value, for tests and checks).
    pub fn speed_rad_s(&self) -> f64 {
        self.x[1]
    }

    /// Winding current, A (true value).
    pub fn current_a(&self) -> f64 {
        self.x[2]
    }

    /// Shaft angle since start, rad.
    pub fn angle_rad(&self) -> f64 {
        self.x[0]
    }

    /// The bridge voltage applied during the last period, V.
    pub fn applied_voltage_v(&self) -> f64 {
        self.applied_v
    }

    /// The encoder's cumulative count (wrapping like the hardware counter).
    pub fn encoder_count(&self) -> i32 {
        let counts = self.x[0] * self.mock.counts_per_rev as f64 / std::f64::consts::TAU;
        (counts.floor() as i64) as i32
    }

    /// One current-sensor reading: the true current plus the residual offset and
    /// noise, quantized to the ADC resolution.
    pub fn sense_current_a(&mut self) -> f64 {
        let noise = if self.mock.current_noise_a > 0.0 {
            self.noise.sample(&mut self.rng)
        } else {
            // Keep the random stream's position independent of the noise setting.
            let _: f64 = self.rng.gen();
            0.0
        };
        let raw = self.x[2] + self.mock.current_offset_a + noise;
        if self.mock.current_lsb_a > 0.0 {
            (raw / self.mock.current_lsb_a).round() * self.mock.current_lsb_a
        } else {
            raw
        }
    }
}

/// The Stribeck friction torque at speed `omega`, computed directly:
/// `(tau_c + (tau_s - tau_c) exp(-(omega / omega_s)^2)) sign(omega)`.
fn stribeck_friction(m: &MockParams, omega: f64) -> f64 {
    let s = (omega / m.stribeck_speed_rad_s).powi(2);
    let mag =
        m.coulomb_friction_n_m + (m.static_friction_n_m - m.coulomb_friction_n_m) * (-s).exp();
    mag * omega.signum()
}

/// The speed beyond which the Stribeck term `(tau_s - tau_c) exp(-s)` is below a
/// quarter of the last bit of `tau_c`, so that adding it rounds back to `tau_c`
/// exactly: [`stribeck_friction`] there equals the Coulomb torque bit for bit
/// (checked by the tests). Infinite (never skip) without Coulomb friction, where no
/// term is negligible; zero when static and Coulomb friction are equal.
fn stribeck_cutoff(m: &MockParams) -> f64 {
    let (c, d) = (
        m.coulomb_friction_n_m,
        m.static_friction_n_m - m.coulomb_friction_n_m,
    );
    if d <= 0.0 {
        return 0.0;
    }
    if !(c > 0.0 && c.is_finite()) {
        return f64::INFINITY;
    }
    let ulp = f64::from_bits(c.to_bits() + 1) - c;
    // exp(-s) <= ulp / (4 d), with one unit of margin on s for exp's own rounding.
    let s = (4.0 * d / ulp).ln().max(0.0) + 1.0;
    m.stribeck_speed_rad_s * s.sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use hopbench_model::params::Params;

    #[test]
    fn the_friction_with_its_cutoff_is_the_direct_stribeck_curve_bit_for_bit() {
        let d = MockParams::default();
        let cases = [
            d,
            MockParams {
                static_friction_n_m: 0.5,
                coulomb_friction_n_m: 1e-9,
                stribeck_speed_rad_s: 3.0,
                ..d
            },
            MockParams {
                static_friction_n_m: 7.0e-3,
                coulomb_friction_n_m: 7.0e-3,
                ..d
            },
            MockParams {
                coulomb_friction_n_m: 0.0,
                ..d
            },
        ];
        for mock in cases {
            let pl = plant(mock);
            let cutoff = pl.stribeck_cutoff_rad_s;
            // Every speed from standstill to well past the cutoff, densely around it.
            let top = if cutoff.is_finite() {
                3.0 * cutoff + 10.0
            } else {
                1000.0
            };
            let mut speeds: Vec<f64> = (0..200_000).map(|k| top * k as f64 / 200_000.0).collect();
            if cutoff.is_finite() {
                speeds.extend((-1000..1000).map(|k| cutoff * (1.0 + k as f64 * 1e-6)));
            }
            for w in speeds {
                for w in [w, -w] {
                    let (a, b) = (pl.friction(w), stribeck_friction(&mock, w));
                    assert_eq!(
                        a.to_bits(),
                        b.to_bits(),
                        "{mock:?} at {w} rad/s: {a} vs {b}"
                    );
                }
            }
        }
        // The default plant's cutoff is well inside the campaigns' speeds.
        let cutoff = plant(MockParams::default()).stribeck_cutoff_rad_s;
        assert!((100.0..150.0).contains(&cutoff), "{cutoff}");
    }

    #[test]
    fn a_spin_up_and_brake_with_the_cutoff_is_the_direct_computation_bit_for_bit() {
        let mut fast = plant(MockParams::default());
        let mut direct = fast.clone();
        direct.stribeck_cutoff_rad_s = f64::INFINITY; // exp at every substep
        let mut peak: f64 = 0.0;
        for (volts, ticks) in [(24.0, 3000), (9.0, 2000), (-24.0, 600), (0.0, 2000)] {
            for p in [&mut fast, &mut direct] {
                p.set_enabled(true);
                p.set_voltage(volts);
            }
            for _ in 0..ticks {
                fast.step();
                direct.step();
                assert_eq!(fast.x, direct.x);
                assert_eq!(fast.stuck, direct.stuck);
                peak = peak.max(fast.speed_rad_s());
            }
        }
        assert!(
            peak > 2.0 * fast.stribeck_cutoff_rad_s,
            "the run crosses the cutoff: {peak}"
        );
    }

    #[test]
    fn the_cutoff_skips_nothing_without_coulomb_friction_and_everything_without_stribeck() {
        let d = MockParams::default();
        let none = MockParams {
            coulomb_friction_n_m: 0.0,
            ..d
        };
        assert_eq!(stribeck_cutoff(&none), f64::INFINITY);
        let flat = MockParams {
            static_friction_n_m: d.coulomb_friction_n_m,
            ..d
        };
        assert_eq!(stribeck_cutoff(&flat), 0.0);
    }

    fn plant(mock: MockParams) -> Plant {
        let p = Params::default_paper();
        Plant::new(p.motor, p.bench, mock, p.bench.sample_time_s).unwrap()
    }

    fn frictionless() -> MockParams {
        MockParams {
            coulomb_friction_n_m: 0.0,
            static_friction_n_m: 0.0,
            pwm_steps: 65535,
            ..MockParams::default()
        }
    }

    #[test]
    fn steady_speed_matches_the_linear_model_without_coulomb_friction() {
        let p = Params::default_paper();
        let m = p.motor;
        let mut pl = plant(frictionless());
        pl.set_enabled(true);
        let v = 10.0;
        pl.set_voltage(v);
        for _ in 0..40_000 {
            pl.step();
        }
        // omega_ss = K v / (R b + K^2), from the model's equilibrium.
        let k = m.emf_constant_v_s_rad;
        let expect = k * v / (m.resistance_ohm * m.friction_n_m_s + k * k);
        assert!(
            (pl.speed_rad_s() - expect).abs() < 1e-3 * expect,
            "{} vs {expect}",
            pl.speed_rad_s()
        );
    }

    #[test]
    fn substep_count_does_not_change_the_linear_response() {
        // Exact ZOH: the same trajectory whatever the substep count (no current limit).
        let run = |substeps| {
            let mut pl = plant(MockParams {
                substeps,
                ..frictionless()
            });
            pl.set_enabled(true);
            pl.set_voltage(5.0);
            for _ in 0..200 {
                pl.step();
            }
            pl.speed_rad_s()
        };
        let (a, b) = (run(1), run(50));
        assert!((a - b).abs() < 1e-9 * a.abs().max(1.0), "{a} vs {b}");
    }

    #[test]
    fn supply_limit_bounds_the_current() {
        let mut pl = plant(MockParams::default());
        pl.set_enabled(true);
        pl.set_voltage(24.0);
        let mut peak: f64 = 0.0;
        for _ in 0..2000 {
            pl.step();
            peak = peak.max(pl.current_a().abs());
        }
        assert!(peak <= 2.0 + 1e-12, "peak {peak}");
        assert!(
            peak > 1.99,
            "stall current 24/11.36 A exceeds 2 A: the limit acts"
        );
        // Braking by inversion from speed is limited the same way.
        pl.set_voltage(-24.0);
        for _ in 0..20 {
            pl.step();
            assert!(pl.current_a() >= -2.0 - 1e-12);
        }
        assert!(pl.current_a() < -1.99);
    }

    #[test]
    fn static_friction_holds_a_small_torque_and_coulomb_friction_stops_a_coast() {
        let mut pl = plant(MockParams::default());
        pl.set_enabled(true);
        pl.set_voltage(0.5); // 0.5 V / 11.36 ohm * K = 2.1e-3 N m < breakaway
        for _ in 0..1000 {
            pl.step();
        }
        assert_eq!(pl.speed_rad_s(), 0.0);
        pl.set_voltage(12.0);
        for _ in 0..4000 {
            pl.step();
        }
        assert!(pl.speed_rad_s() > 100.0);
        pl.set_enabled(false);
        for _ in 0..40_000 {
            pl.step();
        }
        assert_eq!(
            pl.speed_rad_s(),
            0.0,
            "coasts to a standstill, never reverses"
        );
    }

    #[test]
    fn pwm_quantizes_the_voltage() {
        let mut pl = plant(MockParams {
            pwm_steps: 15,
            ..MockParams::default()
        });
        pl.set_enabled(true);
        pl.set_voltage(1.0);
        pl.step();
        assert_eq!(pl.applied_voltage_v(), 24.0 / 15.0, "rounded to 1/15 duty");
        pl.set_voltage(-100.0);
        pl.step();
        assert_eq!(pl.applied_voltage_v(), -24.0, "saturated at the supply");
        pl.set_enabled(false);
        pl.step();
        assert_eq!(pl.applied_voltage_v(), 0.0);
    }

    #[test]
    fn encoder_counts_revolutions() {
        let mut pl = plant(frictionless());
        pl.set_enabled(true);
        pl.set_voltage(12.0);
        for _ in 0..2000 {
            pl.step();
        }
        let revs = pl.angle_rad() / std::f64::consts::TAU;
        let counts = pl.encoder_count() as f64;
        assert!((counts - revs * 1024.0).abs() <= 1.0, "{counts} vs {revs}");
    }

    #[test]
    fn current_sensor_is_offset_noisy_and_reproducible() {
        let mut a = plant(MockParams::default());
        let mut b = plant(MockParams::default());
        let xs: Vec<f64> = (0..2000).map(|_| a.sense_current_a()).collect();
        let ys: Vec<f64> = (0..2000).map(|_| b.sense_current_a()).collect();
        assert_eq!(xs, ys, "same seed, same readings");
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let sd = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64).sqrt();
        assert!((mean + 0.001).abs() < 0.002, "offset {mean}");
        assert!((sd - 0.015).abs() < 0.003, "noise {sd}");
        let mut c = plant(MockParams {
            seed: 2,
            ..MockParams::default()
        });
        let zs: Vec<f64> = (0..2000).map(|_| c.sense_current_a()).collect();
        assert_ne!(xs, zs);
    }

    #[test]
    fn a_plant_refuses_mock_parameters_out_of_range_by_name() {
        let p = Params::default_paper();
        let bad = MockParams {
            pwm_steps: 0,
            ..MockParams::default()
        };
        let e = Plant::new(p.motor, p.bench, bad, p.bench.sample_time_s).unwrap_err();
        assert!(
            matches!(
                e,
                PlantError::Mock(MockParamsError::Field {
                    field: "pwm_steps",
                    ..
                })
            ),
            "{e:?}"
        );
        assert!(e.to_string().contains("[mock] pwm_steps = 0"), "{e}");
    }
}
