//! The mock device's parameters: the `[mock]` table of the robot file, which says
//! what the paper's tables do not about the bench hardware the mock simulates
//! (encoder, PWM, friction, current sensor). Plain data, parsed and validated with
//! the rest of the robot file ([`crate::params::Params`]); the mock device
//! (`hopbench-sim`) runs on it.
use serde::{Deserialize, Serialize};

/// The `[mock]` table of the robot file: what the paper's tables do not say about
/// the bench hardware. Every field has a default, documented on the field.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MockParams {
    /// Seed of the noise generator; the same seed gives the same run bit for bit.
    /// TOML integers are signed: the file holds the seed's 64 bits as an `i64`
    /// (seeds above `i64::MAX` are written negative and read back unchanged).
    #[serde(with = "seed_bits")]
    pub seed: u64,
    /// Encoder counts per flywheel revolution, x4 quadrature (the bench's 256-line
    /// optical encoder gives 1024; the firmware is told the same number).
    pub counts_per_rev: u32,
    /// PWM resolution of the bridge drive, steps from zero to full duty (the board's
    /// TCC0 at 20 kHz from the 48 MHz clock counts 48e6 / 20e3 = 2400 per period:
    /// 2400 steps, about 11.2 bits).
    pub pwm_steps: u32,
    /// Coulomb (kinetic) friction torque, N m.
    pub coulomb_friction_n_m: f64,
    /// Breakaway (static) friction torque, N m; at least the Coulomb torque.
    pub static_friction_n_m: f64,
    /// Speed scale of the Stribeck decay from static to Coulomb friction, rad/s.
    pub stribeck_speed_rad_s: f64,
    /// Residual offset of the current sensor after calibration, A.
    pub current_offset_a: f64,
    /// Standard deviation of the current-sensor noise, A.
    pub current_noise_a: f64,
    /// Current-sensor resolution, A per ADC count, as on the board: one count of the
    /// 12-bit ADC over 3.3 V is 3.3 / 4096 = 0.806 mV at the pin, 1.5 times that
    /// (1.209 mV) at the ACS712 output behind the 2/3 divider, and the ACS712-05B
    /// gives 185 mV/A: 1.209 mV / 185 mV/A = 6.53 mA.
    pub current_lsb_a: f64,
    /// Integration substeps per control period.
    pub substeps: u32,
    // Wiring faults: what a bench wired wrong does, for `hopbench selftest` to find.
    // All off by default. A wrong encoder figure is not one of them: it is the robot
    // file's `[bench] encoder_counts_per_rev` differing from `counts_per_rev`.
    /// Encoder channels A and B swapped: the count runs backwards.
    pub encoder_swapped: bool,
    /// The motor's two leads swapped at the bridge, the current sensor (in series on
    /// a motor lead) moving with them: the motor turns backwards under a forward
    /// voltage and the sensor reads its (negative) current.
    pub motor_leads_swapped: bool,
    /// The current sensor fitted the wrong way round: its reading has the wrong sign.
    pub current_sensor_reversed: bool,
    /// The simulated motor's back-emf constant K is the robot file's times this (a
    /// motor that differs from its file).
    pub emf_constant_factor: f64,
    /// The simulated motor's winding resistance R is the robot file's times this.
    pub resistance_factor: f64,
}

impl Default for MockParams {
    fn default() -> Self {
        Self {
            seed: 1,
            counts_per_rev: 1024,
            pwm_steps: 2400,
            coulomb_friction_n_m: 4.0e-3,
            static_friction_n_m: 6.0e-3,
            stribeck_speed_rad_s: 20.0,
            current_offset_a: -0.001,
            current_noise_a: 0.015,
            current_lsb_a: 3.3 / 4096.0 * 1.5 / 0.185,
            substeps: 10,
            encoder_swapped: false,
            motor_leads_swapped: false,
            current_sensor_reversed: false,
            emf_constant_factor: 1.0,
            resistance_factor: 1.0,
        }
    }
}

/// Why `[mock]` parameters were refused.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum MockParamsError {
    /// A field is out of its range.
    #[error("[mock] {field} = {value} is invalid: {why}")]
    Field {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f64,
        /// What it must be.
        why: &'static str,
    },
}

impl MockParams {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), MockParamsError> {
        let bad = |field, value, why| Err(MockParamsError::Field { field, value, why });
        let nonneg = |x: f64| x.is_finite() && x >= 0.0;
        if self.counts_per_rev == 0 {
            return bad("counts_per_rev", 0.0, "must be at least 1");
        }
        if !(1..=1 << 24).contains(&self.pwm_steps) {
            return bad("pwm_steps", self.pwm_steps as f64, "must be 1 to 2^24");
        }
        if !(1..=1000).contains(&self.substeps) {
            return bad("substeps", self.substeps as f64, "must be 1 to 1000");
        }
        for (field, v) in [
            ("coulomb_friction_n_m", self.coulomb_friction_n_m),
            ("current_noise_a", self.current_noise_a),
            ("current_lsb_a", self.current_lsb_a),
        ] {
            if !nonneg(v) {
                return bad(field, v, "must be finite and >= 0");
            }
        }
        if !(self.static_friction_n_m.is_finite()
            && self.static_friction_n_m >= self.coulomb_friction_n_m)
        {
            return bad(
                "static_friction_n_m",
                self.static_friction_n_m,
                "must be finite and >= coulomb_friction_n_m",
            );
        }
        if !(self.stribeck_speed_rad_s.is_finite() && self.stribeck_speed_rad_s > 0.0) {
            return bad(
                "stribeck_speed_rad_s",
                self.stribeck_speed_rad_s,
                "must be finite and > 0",
            );
        }
        if !self.current_offset_a.is_finite() {
            return bad("current_offset_a", self.current_offset_a, "must be finite");
        }
        for (field, v) in [
            ("emf_constant_factor", self.emf_constant_factor),
            ("resistance_factor", self.resistance_factor),
        ] {
            if !(v.is_finite() && (0.1..=10.0).contains(&v)) {
                return bad(field, v, "must be between 0.1 and 10");
            }
        }
        Ok(())
    }
}

/// The seed as the 64 bits of a TOML (signed) integer.
mod seed_bits {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(seed: &u64, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_i64(*seed as i64)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<u64, D::Error> {
        i64::deserialize(d).map(|bits| bits as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_are_valid_and_each_range_is_checked() {
        assert_eq!(MockParams::default().validate(), Ok(()));
        let d = MockParams::default();
        for (bad, field) in [
            (
                MockParams {
                    counts_per_rev: 0,
                    ..d
                },
                "counts_per_rev",
            ),
            (MockParams { pwm_steps: 0, ..d }, "pwm_steps"),
            (MockParams { substeps: 0, ..d }, "substeps"),
            (
                MockParams {
                    current_noise_a: f64::NAN,
                    ..d
                },
                "current_noise_a",
            ),
            (
                MockParams {
                    stribeck_speed_rad_s: 0.0,
                    ..d
                },
                "stribeck_speed_rad_s",
            ),
            (
                MockParams {
                    current_offset_a: f64::INFINITY,
                    ..d
                },
                "current_offset_a",
            ),
            (
                MockParams {
                    emf_constant_factor: 0.0,
                    ..d
                },
                "emf_constant_factor",
            ),
            (
                MockParams {
                    resistance_factor: f64::NAN,
                    ..d
                },
                "resistance_factor",
            ),
        ] {
            match bad.validate() {
                Err(MockParamsError::Field { field: f, .. }) => assert_eq!(f, field),
                Ok(()) => panic!("{field} accepted"),
            }
        }
    }
}
