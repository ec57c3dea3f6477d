//! Fixed facts about the device and the compiled-in default configuration.
//!
//! The default gains were designed offline for Ts = 0.5 ms from the paper's
//! "Estimated parameters of the motor" table (J = 3.42e-5 kg m^2, b = 2.20e-5 N m s,
//! K = 47.96e-3 V/(rad/s), L = 7.75e-3 H, R = 11.36 ohm): zero-order-hold
//! discretization of x = [omega, i], A = [[-b/J, K/J], [-K/L, -R/L]], B = [0, 1/L]
//! (Phi = [[0.998817, 0.496727], [-0.002192, 0.479836]], Gamma = [0.017968, 0.045713]),
//! closed-loop poles for a 2 % settling time of 0.1 s with 0 % overshoot: a critically
//! damped pair at s = -4 / 0.1 = -40 rad/s (the standard t_s = 4 / (zeta omega_n)
//! mapping), z = exp(-40 Ts); K by Ackermann's formula and G = (H (I - Phi + Gamma K)^-1
//! Gamma)^-1 (dC21). The firmware cannot run the host design, so the results are
//! constants here; `bench/tests/firmware_defaults.rs` checks them against the host's
//! `hopbench::model::design`.

use hopbench_protocol::{Config, Limits};

/// Default state-feedback gain on the speed, V per rad/s (see the module docs).
pub const DEFAULT_K1: f32 = -0.036_110_87;
/// Default state-feedback gain on the current, V per A (see the module docs).
pub const DEFAULT_K2: f32 = -10.524_213;
/// Default reference gain, V per rad/s (see the module docs).
pub const DEFAULT_G: f32 = 0.012_232_52;
/// Control period the default gains were designed for, microseconds.
pub const DEFAULT_SAMPLE_TIME_US: u32 = 500;

/// Back-EMF constant of the paper's motor, V per rad/s; bounds the reachable speed.
pub const MOTOR_BACK_EMF_V_PER_RAD_S: f32 = 47.96e-3;
/// Supply of the paper's bench, V.
pub const MKR1000_SUPPLY_V: f32 = 24.0;
/// Current limit of the paper's bench supply, A.
pub const MKR1000_SUPPLY_A: f32 = 2.0;
/// Range of the ACS712-05B current sensor, A: the highest trip threshold allowed.
pub const MKR1000_SENSOR_RANGE_A: f32 = 5.0;
/// Encoder counts per flywheel revolution on the bench (256-line encoder, x4
/// quadrature); change it with the encoder.
pub const MKR1000_COUNTS_PER_REV: u32 = 1024;
/// Overspeed trip as a fraction of the no-load speed (supply / back-EMF constant).
///
/// On its own supply the motor cannot pass its no-load speed, so reaching it means a
/// measurement fault or an outside drive; spin-up targets must stay below
/// [`crate::profile::TARGET_TRIP_MARGIN`] of the trip. With friction the motor reaches
/// about 90 % of the no-load speed, so every speed the host planner accepts (it bounds
/// omega_f by the steady-state speed at the supply) stays within the targets allowed.
pub const SPEED_HEADROOM: f32 = 1.0;

/// Fixed facts about the device (compiled into the board; from the robot file in the mock).
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceParams {
    /// Control period, microseconds (500 by default).
    pub sample_time_us: u32,
    /// Encoder counts per flywheel revolution (x4 quadrature).
    pub counts_per_rev: u32,
    /// Hard limits of the device and its supply.
    pub limits: Limits,
    /// Firmware version (semver).
    pub firmware_version: &'static str,
    /// Firmware build identifier.
    pub build_id: &'static str,
    /// Unique device identifier (the SAMD21 serial number on the board).
    pub device_id: [u8; 16],
    /// Configuration in force before the first `Configure` (gains designed for Ts = 0.5 ms).
    pub default_config: Config,
}

impl DeviceParams {
    /// The paper's bench: MKR1000, BTS7960, ACS712-05B, 24 V / 2 A supply.
    pub fn mkr1000_default() -> Self {
        let max_speed = SPEED_HEADROOM * MKR1000_SUPPLY_V / MOTOR_BACK_EMF_V_PER_RAD_S;
        let limits = Limits {
            supply_voltage_v: MKR1000_SUPPLY_V,
            supply_current_a: MKR1000_SUPPLY_A,
            max_speed_rad_s: max_speed,
            max_current_a: MKR1000_SENSOR_RANGE_A,
        };
        DeviceParams {
            sample_time_us: DEFAULT_SAMPLE_TIME_US,
            counts_per_rev: MKR1000_COUNTS_PER_REV,
            limits,
            firmware_version: env!("CARGO_PKG_VERSION"),
            build_id: match option_env!("HOPBENCH_BUILD_ID") {
                Some(id) => id,
                None => "dev",
            },
            device_id: [0; 16],
            default_config: Config {
                k1: DEFAULT_K1,
                k2: DEFAULT_K2,
                g: DEFAULT_G,
                ki: 0.0,
                sample_time_us: DEFAULT_SAMPLE_TIME_US,
                max_speed_rad_s: max_speed,
                max_voltage_v: MKR1000_SUPPLY_V,
                max_current_a: 0.9 * MKR1000_SENSOR_RANGE_A,
                telemetry_decimation: 1,
                watchdog_timeout_ms: 500,
            },
        }
    }

    /// Control period in seconds, never zero.
    pub fn sample_time_s(&self) -> f32 {
        self.sample_time_us.max(1) as f32 * 1e-6
    }
}

fn finite_positive(x: f32) -> bool {
    x.is_finite() && x > 0.0
}

/// Checks a `Configure` against the device: `BadParameter` for non-finite gains, a
/// period other than the device's, a non-positive threshold, a zero decimation or a
/// link-watchdog timeout of 0 (the device never runs without its host-link watchdog);
/// `OutOfLimits` for a voltage above the supply, a current above the sensor range or
/// an overspeed threshold above the device's maximum speed.
pub fn validate_config(
    config: &Config,
    params: &DeviceParams,
) -> Result<(), hopbench_protocol::NackReason> {
    use hopbench_protocol::NackReason::{BadParameter, OutOfLimits};
    let gains_ok = config.k1.is_finite()
        && config.k2.is_finite()
        && config.g.is_finite()
        && config.ki.is_finite();
    if !gains_ok
        || config.sample_time_us != params.sample_time_us
        || !finite_positive(config.max_speed_rad_s)
        || !finite_positive(config.max_voltage_v)
        || !finite_positive(config.max_current_a)
        || config.telemetry_decimation == 0
        || config.watchdog_timeout_ms == 0
    {
        return Err(BadParameter);
    }
    let l = &params.limits;
    if config.max_voltage_v > l.supply_voltage_v
        || config.max_current_a > l.max_current_a
        || config.max_speed_rad_s > l.max_speed_rad_s
    {
        return Err(OutOfLimits);
    }
    Ok(())
}
