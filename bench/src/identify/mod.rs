//! Identification of the DC motor parameters J, b, K, L, R (dC10) from recordings.
//!
//! A recording holds, per control tick, the applied voltage u, the current i and the
//! flywheel speed omega. The identification runs in three stages:
//!
//! 1. [`linear`]: equation-error least squares on the discretized equations,
//!    regressing the increments omega\[k+1\]-omega\[k\] and i\[k+1\]-i\[k\] on
//!    (omega\[k\], i\[k\], u\[k\]); Phi and Gamma are mapped back to the five
//!    parameters. A second candidate regresses the continuous equations with
//!    difference quotients. Both are fast and need no start value but are biased by
//!    noisy regressors (errors in variables) and by the speed estimate's filtering,
//!    so they only start
//! 2. [`nonlinear`]: an output-error fit. The model, driven by the recorded voltage,
//!    is simulated with [`hopbench_model::motor::MotorModel::discretize`]; its speed
//!    goes through the same filter as the firmware's encoder estimate (window mean
//!    extrapolated over its lag, [`SpeedEstimate`]); its speed and current are fitted
//!    to the measured ones by Levenberg-Marquardt (the `levenberg-marquardt` crate)
//!    in the logarithms of the free parameters, any subset being fixed. The start is
//!    whichever linear candidate (or the robot file's motor) simulates closest.
//! 3. [`uncertainty`]: standard errors and 95 % intervals from the Jacobian at the
//!    optimum (`s^2 (J^T J)^-1`), the RMS residuals, and the parameter combinations
//!    the data cannot distinguish.
//!
//! Samples with the outputs off (phases idle and fault) are an open winding: no
//! current, the flywheel coasting. Samples at the supply's current limit (the supply
//! sags there, so the recorded voltage is not the applied one) are simulated with
//! the measured current driving the mechanical equation only
//! ([`Dataset::with_current_limit`]). On request the fit adds a Coulomb friction
//! torque and a current-sensor offset ([`Extra`]), which dC10 does not have.
//!
//! # Which phase carries information about which parameter
//!
//! The two equations of dC10 are `J dω/dt = K i − b ω` (mechanical) and
//! `L di/dt = u − K ω − R i` (electrical). The mechanical equation alone only fixes
//! the ratios K/J and b/J; the absolute scale comes from the electrical one, which
//! fixes K, R and L in volts. So J is only ever known through K: J = K / (K/J), and
//! fixing J (known from the flywheel's geometry, as the paper did) tightens K and b.
//!
//! - **Voltage at rest** (ω = 0, start of spin-up): u = R i, so R alone.
//! - **Spin-up** (voltage and current high, speed rising): the acceleration per amp
//!   gives K/J; since i is large while ω changes, u = R i + K ω separates R from K.
//! - **Hold** (constant speed): dω/dt = 0 gives b/K = i/ω, so b from the small
//!   holding current (an offset of the current sensor or a Coulomb friction lands
//!   here: both inflate b unless fitted); u = R i + K ω with a small i mostly
//!   fixes K. Hold alone (a constant voltage) shows one steady state only and cannot
//!   separate anything: such data is refused.
//! - **Brake by voltage inversion**: u < 0 with i < 0 while ω is still high is the
//!   strongest separation of R from K (the two terms of u = R i + K ω have opposite
//!   signs); the deceleration per amp gives K/J again. At the supply's current limit
//!   the voltage is unknown and the brake informs K/J and b/J only.
//! - **Voltage steps** (start of spin-up and of braking, and the controller's
//!   corrections on a noisy current): L only, through the current transient of time
//!   constant L/R. With the paper's motor L/R = 0.68 ms, one or two samples at
//!   Ts = 0.5 ms: L is then found to a few percent on the mock's noise, but a motor
//!   with L/R well below the sample time, or decimated telemetry, leaves L
//!   undetermined, and [`uncertainty`] says so (poorly determined, weak direction
//!   along ln L) rather than printing a confident number.
//!
//! A recording with no motion (the speed never leaves the noise) or with a constant
//! voltage is refused with that reason ([`IdentifyError::NoMotion`],
//! [`IdentifyError::ConstantVoltage`]).
//!
//! The standard errors assume white measurement noise and a correct model; an
//! unmodelled effect (Stribeck friction below 150 rad/s, a sensor lag) makes the
//! residuals correlated and the intervals too narrow: a large RMS residual next to
//! small standard errors is the sign of it.

pub mod data;
pub mod linear;
pub mod nonlinear;
pub mod plot;
pub mod uncertainty;

use std::fmt;

use serde::Serialize;

use hopbench_model::params::MotorParams;

pub use data::{Dataset, Series, SpeedEstimate};
pub use nonlinear::{Effects, Extra};
pub use uncertainty::{EffectEstimate, Identification, ParamEstimate, WeakDirection};

/// One of the five motor parameters of dC10.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Param {
    /// Inertia of rotor and flywheel, kg m^2.
    J,
    /// Viscous friction, N m s.
    #[serde(rename = "b")]
    B,
    /// Back-emf / torque constant, V s/rad.
    K,
    /// Winding inductance, H.
    L,
    /// Winding resistance, ohm.
    R,
}

impl Param {
    /// All five, in the order J, b, K, L, R.
    pub const ALL: [Param; 5] = [Param::J, Param::B, Param::K, Param::L, Param::R];

    /// The symbol as in the paper (J, b, K, L, R).
    pub fn symbol(self) -> &'static str {
        match self {
            Param::J => "J",
            Param::B => "b",
            Param::K => "K",
            Param::L => "L",
            Param::R => "R",
        }
    }

    /// The unit of the parameter.
    pub fn unit(self) -> &'static str {
        match self {
            Param::J => "kg m^2",
            Param::B => "N m s",
            Param::K => "V s/rad",
            Param::L => "H",
            Param::R => "ohm",
        }
    }

    /// Parses a symbol (case-insensitive: the five letters are distinct).
    pub fn from_symbol(s: &str) -> Option<Param> {
        match s.trim().to_ascii_lowercase().as_str() {
            "j" => Some(Param::J),
            "b" => Some(Param::B),
            "k" => Some(Param::K),
            "l" => Some(Param::L),
            "r" => Some(Param::R),
            _ => None,
        }
    }

    /// The value of this parameter in `m`.
    pub fn get(self, m: &MotorParams) -> f64 {
        match self {
            Param::J => m.inertia_kg_m2,
            Param::B => m.friction_n_m_s,
            Param::K => m.emf_constant_v_s_rad,
            Param::L => m.inductance_h,
            Param::R => m.resistance_ohm,
        }
    }

    /// Sets this parameter in `m` to `v`.
    pub fn set(self, m: &mut MotorParams, v: f64) {
        match self {
            Param::J => m.inertia_kg_m2 = v,
            Param::B => m.friction_n_m_s = v,
            Param::K => m.emf_constant_v_s_rad = v,
            Param::L => m.inductance_h = v,
            Param::R => m.resistance_ohm = v,
        }
    }
}

impl fmt::Display for Param {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.symbol())
    }
}

/// Parameters held at known values during the fit (`--fix J=3.42e-5,R=11.36`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Fixed(Vec<(Param, f64)>);

impl Fixed {
    /// No parameter fixed.
    pub fn none() -> Fixed {
        Fixed(Vec::new())
    }

    /// Fixes `p` to `v`, replacing an earlier value.
    pub fn with(mut self, p: Param, v: f64) -> Fixed {
        self.0.retain(|(q, _)| *q != p);
        self.0.push((p, v));
        self
    }

    /// The fixed value of `p`, if it is fixed.
    pub fn get(&self, p: Param) -> Option<f64> {
        self.0.iter().find(|(q, _)| *q == p).map(|(_, v)| *v)
    }

    /// Whether `p` is fixed.
    pub fn contains(&self, p: Param) -> bool {
        self.get(p).is_some()
    }

    /// Parses `NAME=VALUE[,NAME=VALUE...]`; every value must be finite and > 0
    /// (b may be 0).
    pub fn parse(text: &str) -> Result<Fixed, IdentifyError> {
        let mut out = Fixed::none();
        for item in text.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let bad = |reason: &str| IdentifyError::BadFix {
                item: item.to_string(),
                reason: reason.to_string(),
            };
            let (name, value) = item
                .split_once('=')
                .ok_or_else(|| bad("expected NAME=VALUE, e.g. J=3.42e-5"))?;
            let p = Param::from_symbol(name)
                .ok_or_else(|| bad("unknown parameter; use one of J, b, K, L, R"))?;
            let v: f64 = value
                .trim()
                .parse()
                .map_err(|_| bad("the value is not a number"))?;
            let ok = v.is_finite() && (v > 0.0 || (p == Param::B && v == 0.0));
            if !ok {
                return Err(bad(if p == Param::B {
                    "b must be finite and >= 0"
                } else {
                    "the value must be finite and > 0"
                }));
            }
            if out.contains(p) {
                return Err(bad("parameter given twice"));
            }
            out = out.with(p, v);
        }
        Ok(out)
    }

    /// `m` with the fixed values written in.
    pub fn apply(&self, mut m: MotorParams) -> MotorParams {
        for &(p, v) in &self.0 {
            p.set(&mut m, v);
        }
        m
    }

    /// The parameters left free, in the order of [`Param::ALL`].
    pub fn free(&self) -> Vec<Param> {
        Param::ALL
            .into_iter()
            .filter(|p| !self.contains(*p))
            .collect()
    }
}

/// Why an identification was refused or failed.
#[derive(Debug, thiserror::Error)]
pub enum IdentifyError {
    /// A recording could not be read or holds no usable telemetry.
    #[error("{path}: {reason}")]
    Recording {
        /// The recording.
        path: String,
        /// What was wrong.
        reason: String,
    },
    /// No recording was given.
    #[error("no recording given")]
    NoData,
    /// Too few consecutive samples to fit anything.
    #[error("only {got} usable sample steps (at least {need} needed)")]
    TooFewSamples {
        /// Steps found.
        got: usize,
        /// Steps needed.
        need: usize,
    },
    /// The flywheel never moved beyond the noise: J, b and K leave no trace.
    #[error(
        "no motion: the speed never exceeds {peak_rad_s:.3} rad/s (needs {threshold_rad_s:.3} rad/s \
         above the noise); a flywheel at rest carries no information on J, b or K"
    )]
    NoMotion {
        /// Largest |speed| seen, rad/s.
        peak_rad_s: f64,
        /// Motion threshold, rad/s.
        threshold_rad_s: f64,
    },
    /// The voltage never changed: only one steady state is seen.
    #[error(
        "constant voltage only (u = {volts:.4} V in every sample): a constant input shows a \
         single steady state, which cannot separate J, b, K, L and R"
    )]
    ConstantVoltage {
        /// The voltage, V.
        volts: f64,
    },
    /// A `--fix` item was malformed.
    #[error("bad --fix item `{item}`: {reason}")]
    BadFix {
        /// The item as given.
        item: String,
        /// What was wrong.
        reason: String,
    },
    /// Every parameter is fixed.
    #[error("all five parameters are fixed: nothing to identify")]
    NothingFree,
    /// The numerical fit failed.
    #[error("the fit failed: {0}")]
    FitFailed(String),
    /// The plot could not be drawn or written.
    #[error("cannot write plot {path}: {source}")]
    Plot {
        /// The plot file.
        path: String,
        /// What went wrong (the plotting backend's error).
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// Options of [`identify`].
#[derive(Debug, Clone)]
pub struct Options {
    /// Parameters held at known values.
    pub fixed: Fixed,
    /// Fallback start for parameters the linear stage cannot give a physical value
    /// (usually the robot file's motor section).
    pub fallback: MotorParams,
    /// Effects beyond dC10 to fit as well (Coulomb friction, current-sensor offset).
    pub extras: Vec<Extra>,
}

/// Identifies the motor parameters from `data`: refuses uninformative data, then runs
/// the linear start, the nonlinear refinement and the uncertainty analysis.
pub fn identify(data: &Dataset, opts: &Options) -> Result<Identification, IdentifyError> {
    if opts.fixed.free().is_empty() {
        return Err(IdentifyError::NothingFree);
    }
    data.check_excitation()?;
    let start = linear::fit(data)?;
    let candidates = [
        start.params_or(&opts.fallback),
        start.algebraic_or(&opts.fallback),
        opts.fallback,
    ];
    let start_params = candidates
        .into_iter()
        .map(|m| opts.fixed.apply(m))
        .min_by(|a, b| nonlinear::start_cost(data, a).total_cmp(&nonlinear::start_cost(data, b)))
        .unwrap_or(opts.fallback);
    let fit = nonlinear::fit(data, start_params, &opts.fixed, &opts.extras)?;
    Ok(uncertainty::analyse(data, &fit, start, &opts.fixed))
}

#[cfg(test)]
mod damaged_tests;
#[cfg(test)]
pub(crate) mod testdata;

#[cfg(test)]
mod tests {
    use super::testdata::{mock_plant_params, mock_run, paper_like};
    use super::*;

    fn opts(fixed: Fixed) -> Options {
        Options {
            fixed,
            fallback: hopbench_model::params::Params::default_paper().motor,
            extras: vec![],
        }
    }

    #[test]
    fn recovers_the_mock_plant_within_5_percent() {
        let truth = paper_like();
        // A 5 A supply: braking at -24 V from 300 rad/s (4.3 A) stays linear.
        let d = mock_run(&truth, mock_plant_params(), 300.0, 5.0);
        let id = identify(&d, &opts(Fixed::none())).unwrap();
        for p in [Param::J, Param::B, Param::K, Param::R] {
            let (e, t) = (id.estimate(p).value, p.get(&truth));
            assert!(((e - t) / t).abs() < 0.05, "{p}: {e} vs {t}");
        }
    }

    #[test]
    fn braking_at_the_supply_limit_is_fitted_through_the_measured_current() {
        // A 2 A supply: the brake at -24 V runs at the limit, the recorded voltage
        // is not the applied one there.
        let truth = paper_like();
        let d = mock_run(&truth, mock_plant_params(), 300.0, 2.0);
        let limited = d.series[0]
            .current_a
            .iter()
            .filter(|i| i.abs() > 1.94)
            .count();
        assert!(
            limited > 50,
            "the test must reach the limit ({limited} samples)"
        );
        let id = identify(&d.clone().with_current_limit(2.0), &opts(Fixed::none())).unwrap();
        for p in [Param::J, Param::B, Param::K, Param::R] {
            let (e, t) = (id.estimate(p).value, p.get(&truth));
            assert!(((e - t) / t).abs() < 0.05, "{p}: {e} vs {t}");
        }
        // Without knowing the limit the fit is wrong: the handling is what recovers it.
        let blind = identify(&d, &opts(Fixed::none())).unwrap();
        let worst = [Param::J, Param::K, Param::R]
            .iter()
            .map(|p| ((blind.estimate(*p).value - p.get(&truth)) / p.get(&truth)).abs())
            .fold(0.0, f64::max);
        assert!(worst > 0.05, "blind fit unexpectedly good: {worst}");
    }

    #[test]
    fn coulomb_friction_and_sensor_offset_are_fitted_on_request() {
        let truth = paper_like();
        let mock = hopbench_sim::MockParams {
            coulomb_friction_n_m: 4e-3,
            static_friction_n_m: 4e-3,
            current_offset_a: 0.012,
            ..mock_plant_params()
        };
        let d = mock_run(&truth, mock, 300.0, 5.0);
        let plain = identify(&d, &opts(Fixed::none())).unwrap();
        let b_plain = plain.estimate(Param::B).value;
        assert!(
            b_plain > 1.2 * truth.friction_n_m_s,
            "Coulomb friction inflates b: {b_plain}"
        );
        let mut o = opts(Fixed::none());
        o.extras = vec![Extra::Coulomb, Extra::CurrentOffset];
        let id = identify(&d, &o).unwrap();
        for p in [Param::J, Param::B, Param::K, Param::R] {
            let (e, t) = (id.estimate(p).value, p.get(&truth));
            assert!(((e - t) / t).abs() < 0.05, "{p}: {e} vs {t}");
        }
        let get = |x: Extra| id.effects.iter().find(|e| e.effect == x).unwrap().value;
        assert!(
            (get(Extra::Coulomb) - 4e-3).abs() < 0.4e-3,
            "{}",
            get(Extra::Coulomb)
        );
        assert!(
            (get(Extra::CurrentOffset) - 0.012).abs() < 0.004,
            "{}",
            get(Extra::CurrentOffset)
        );
    }

    #[test]
    fn several_recordings_are_fitted_together() {
        use super::testdata::{synth, Noise};
        let truth = paper_like();
        let mut d = synth(&truth, 5e-4, Noise::bench(), 21);
        d.series
            .extend(synth(&truth, 5e-4, Noise::bench(), 22).series);
        let one = identify(
            &synth(&truth, 5e-4, Noise::bench(), 21),
            &opts(Fixed::none()),
        )
        .unwrap();
        let two = identify(&d, &opts(Fixed::none())).unwrap();
        assert_eq!(two.series.len(), 2);
        for p in [Param::J, Param::B, Param::K, Param::R] {
            let (e, t) = (two.estimate(p).value, p.get(&truth));
            assert!(((e - t) / t).abs() < 0.05, "{p}: {e} vs {t}");
            let (a, b) = (
                one.estimate(p).relative_std_error.unwrap(),
                two.estimate(p).relative_std_error.unwrap(),
            );
            assert!(b < a, "{p}: twice the data, standard error {b} vs {a}");
        }
    }

    #[test]
    fn fix_parsing() {
        let f = Fixed::parse("J=3.42e-5, r=11.36").unwrap();
        assert_eq!(f.get(Param::J), Some(3.42e-5));
        assert_eq!(f.get(Param::R), Some(11.36));
        assert_eq!(f.free(), vec![Param::B, Param::K, Param::L]);
        assert!(Fixed::parse("b=0").is_ok());
        for (bad, why) in [
            ("J", "NAME=VALUE"),
            ("Q=1", "unknown parameter"),
            ("K=abc", "not a number"),
            ("R=-1", "> 0"),
            ("L=inf", "> 0"),
            ("J=1,J=2", "twice"),
        ] {
            let e = Fixed::parse(bad).unwrap_err().to_string();
            assert!(
                e.contains(why) && e.contains(bad.split(',').next_back().unwrap()),
                "{bad}: {e}"
            );
        }
    }
}
