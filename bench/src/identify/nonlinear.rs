//! The nonlinear refinement: an output-error fit of the simulated response.
//!
//! The motor model ([`MotorModel::discretize`], zero-order hold) is driven by the
//! recorded voltage from each series' first measured state; the residuals are the
//! simulated minus measured speed and current, each divided by its channel's noise
//! scale so that rad/s and A weigh alike. The free parameters are fitted in their
//! logarithms (positive by construction, steps relative) by the `levenberg-marquardt`
//! crate; the Jacobian is by central differences of the simulation. The channel
//! scales start at the signals' RMS and are then re-estimated from the residuals and
//! the fit repeated, so that at the end each scaled channel has unit variance and
//! J^T J is the Fisher information used by [`super::uncertainty`].
//!
//! A step across lost samples is simulated with the voltage held over the longer
//! interval, which is what the device did when it applied that voltage. A step taken
//! with the outputs off (phase idle or fault) is an open winding: no current, the
//! flywheel coasting on its viscous friction. A step at the supply's current limit
//! (the supply sags, so the recorded voltage is not the applied one) takes the
//! measured current as the input of the mechanical equation; its current residual is
//! then zero and not counted.

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{storage::Owned, DMatrix, DVector, Dyn};

use hopbench_model::motor::MotorModel;
use hopbench_model::params::MotorParams;

use super::{Dataset, Fixed, IdentifyError, Param};

/// Relative step of the central-difference Jacobian, in log-parameter units.
const JACOBIAN_STEP: f64 = 1e-6;
/// Box on the log-parameters around the start, ln units (a factor of about 8000).
const LOG_BOX: f64 = 9.0;
/// Weight-refinement passes (fit, re-estimate channel scales, refit).
const PASSES: usize = 3;

/// Simulated speed and current of one series, sample by sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Simulated {
    /// Speed, rad/s.
    pub speed_rad_s: Vec<f64>,
    /// Current, A.
    pub current_a: Vec<f64>,
}

/// Effects beyond dC10 that the fit can estimate on request (they are zero, and
/// not fitted, otherwise).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Effects {
    /// Coulomb friction torque opposing the motion, N m (the mock's
    /// `coulomb_friction_n_m`).
    pub coulomb_n_m: f64,
    /// Offset of the current sensor, A: measured = true + offset.
    pub current_offset_a: f64,
}

/// An effect beyond dC10 to fit along with the motor parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Extra {
    /// [`Effects::coulomb_n_m`], fitted in units of 1 mN m, >= 0.
    Coulomb,
    /// [`Effects::current_offset_a`], fitted in units of 10 mA.
    CurrentOffset,
}

impl Extra {
    /// Name as printed.
    pub fn name(self) -> &'static str {
        match self {
            Extra::Coulomb => "coulomb friction",
            Extra::CurrentOffset => "current offset",
        }
    }

    /// Unit of the value.
    pub fn unit(self) -> &'static str {
        match self {
            Extra::Coulomb => "N m",
            Extra::CurrentOffset => "A",
        }
    }

    /// Physical value per fitted unit.
    pub(crate) fn scale(self) -> f64 {
        match self {
            Extra::Coulomb => 1e-3,
            Extra::CurrentOffset => 1e-2,
        }
    }

    /// Range of the fitted (scaled) value.
    fn bounds(self) -> (f64, f64) {
        match self {
            Extra::Coulomb => (0.0, 1e3),
            Extra::CurrentOffset => (-1e2, 1e2),
        }
    }

    /// The value of this effect in `e`.
    pub fn get(self, e: &Effects) -> f64 {
        match self {
            Extra::Coulomb => e.coulomb_n_m,
            Extra::CurrentOffset => e.current_offset_a,
        }
    }

    fn set(self, e: &mut Effects, v: f64) {
        match self {
            Extra::Coulomb => e.coulomb_n_m = v,
            Extra::CurrentOffset => e.current_offset_a = v,
        }
    }
}

/// Speed scale of the smoothed sign of the Coulomb friction, rad/s: below it the
/// friction fades out, so the simulation does not chatter at standstill.
const COULOMB_SMOOTHING_RAD_S: f64 = 0.5;

/// One step's discretization, as plain numbers for a fast inner loop: Phi
/// (row-major), Gamma, the response to a friction torque (Psi [-1/J, 0] with
/// Psi = A^-1 (Phi - I)) and the coasting decay exp(-b/J dt).
#[derive(Clone, Copy)]
struct StepMatrices {
    dt_us: u64,
    phi: [f64; 4],
    gamma: [f64; 2],
    friction: [f64; 2],
    coast: f64,
}

/// Simulates every series of `data` with motor `m` and no effects beyond dC10; see
/// [`simulate_with`].
pub fn simulate(data: &Dataset, m: &MotorParams) -> Option<Vec<Simulated>> {
    simulate_with(data, m, &Effects::default())
}

/// Simulates every series of `data` with motor `m` and `effects`, each from its
/// first measured state under its recorded voltage; the speed is passed through the
/// series' speed estimate ([`super::SpeedEstimate`]) like the recorded one. `None`
/// when `m` cannot be discretized or the response is not finite.
pub fn simulate_with(data: &Dataset, m: &MotorParams, effects: &Effects) -> Option<Vec<Simulated>> {
    let model = MotorModel::new(*m);
    let (a, _) = model.continuous();
    let a_inv = a.try_inverse()?;
    let mut cache: Vec<StepMatrices> = Vec::new();
    let mut matrices = |dt_us: u64| -> Option<StepMatrices> {
        if let Some(c) = cache.iter().find(|c| c.dt_us == dt_us) {
            return Some(*c);
        }
        let dt = dt_us as f64 * 1e-6;
        let d = model.discretize(dt).ok()?;
        let psi = a_inv * (d.phi - nalgebra::Matrix2::identity());
        let f = psi * nalgebra::Vector2::new(-1.0 / m.inertia_kg_m2, 0.0);
        let c = StepMatrices {
            dt_us,
            phi: [d.phi[(0, 0)], d.phi[(0, 1)], d.phi[(1, 0)], d.phi[(1, 1)]],
            gamma: [d.gamma[0], d.gamma[1]],
            friction: [f[0], f[1]],
            coast: (-m.friction_n_m_s / m.inertia_kg_m2 * dt).exp(),
        };
        cache.push(c);
        Some(c)
    };
    let (tau_c, offset) = (effects.coulomb_n_m, effects.current_offset_a);
    let sign = |w: f64| (w / COULOMB_SMOOTHING_RAD_S).tanh();
    let mut out = Vec::with_capacity(data.series.len());
    for s in &data.series {
        let n = s.len();
        let (mut w0, mut i0) = (s.speed_rad_s[0], s.current_a[0] - offset);
        let mut w = Vec::with_capacity(n);
        let mut c = Vec::with_capacity(n);
        // The recorded speed is the mean over the last `window` steps (each step's
        // mean speed by the trapezoid rule: the mechanical time constant is far longer
        // than a step), optionally extrapolated over half the window; before the
        // first sample the speed is taken as constant. Two ring buffers hold the
        // step means and the window means.
        let est = s.speed_estimate;
        let window = est.window.max(1);
        let mut steps = vec![w0; window];
        let mut means = vec![w0; window];
        let mut pos = 0;
        let mut sum = w0 * window as f64;
        let mut last = matrices(s.time_us.get(1).map_or(1, |t| t - s.time_us[0]))?;
        for k in 0..n {
            let mean = if window == 1 && !est.extrapolated {
                w0
            } else {
                sum / window as f64
            };
            let old = means[pos];
            means[pos] = mean;
            w.push(if est.extrapolated {
                mean + 0.5 * (mean - old)
            } else {
                mean
            });
            c.push(i0 + offset);
            if k + 1 < n {
                let dt_us = s.time_us[k + 1] - s.time_us[k];
                if dt_us != last.dt_us {
                    last = matrices(dt_us)?;
                }
                let (p, g) = (&last.phi, &last.gamma);
                let friction = tau_c * sign(w0);
                // A torque held over the step: the exact mechanical response.
                let mechanical = |torque: f64| {
                    if m.friction_n_m_s > 0.0 {
                        w0 * last.coast + torque / m.friction_n_m_s * (1.0 - last.coast)
                    } else {
                        w0 + torque / m.inertia_kg_m2 * (last.dt_us as f64 * 1e-6)
                    }
                };
                let (mut w1, i1) = if s.outputs_off(k) {
                    // Bridge off: the winding is open, its current gone within
                    // microseconds; the flywheel coasts on its friction.
                    (mechanical(-friction), 0.0)
                } else if s.current_driven_step(k) {
                    // At the supply limit the applied voltage is unknown: the
                    // measured current drives the mechanical equation exactly.
                    let i = 0.5 * (s.current_a[k] + s.current_a[k + 1]) - offset;
                    (
                        mechanical(m.emf_constant_v_s_rad * i - friction),
                        s.current_a[k + 1] - offset,
                    )
                } else {
                    let u = s.voltage_v[k];
                    let f = &last.friction;
                    (
                        p[0] * w0 + p[1] * i0 + g[0] * u + f[0] * friction,
                        p[2] * w0 + p[3] * i0 + g[1] * u + f[1] * friction,
                    )
                };
                if friction != 0.0 && w1.signum() != w0.signum() && s.outputs_off(k) {
                    // Friction alone cannot reverse the motion.
                    w1 = 0.0;
                }
                let step_mean = 0.5 * (w0 + w1);
                sum += step_mean - steps[pos];
                steps[pos] = step_mean;
                pos = (pos + 1) % window;
                (w0, i0) = (w1, i1);
            }
        }
        if !(w0.is_finite() && i0.is_finite()) {
            return None;
        }
        out.push(Simulated {
            speed_rad_s: w,
            current_a: c,
        });
    }
    Some(out)
}

/// Result of the nonlinear refinement.
#[derive(Debug, Clone)]
pub struct NonlinearFit {
    /// The fitted parameters (fixed ones at their fixed values).
    pub params: MotorParams,
    /// The free parameters, in the Jacobian's first columns.
    pub free: Vec<Param>,
    /// The fitted effects beyond dC10, in the Jacobian's last columns (scaled units:
    /// a column is the derivative with respect to the value divided by its scale).
    pub extras: Vec<Extra>,
    /// Their values (zero when not fitted).
    pub effects: Effects,
    /// Jacobian of the scaled residuals with respect to ln(free parameters) and the
    /// scaled extras.
    pub jacobian: DMatrix<f64>,
    /// Scaled residuals at the optimum (speed and current of each sample).
    pub residuals: DVector<f64>,
    /// Final noise scale of the speed channel, rad/s.
    pub scale_speed_rad_s: f64,
    /// Final noise scale of the current channel, A.
    pub scale_current_a: f64,
    /// Simulated response at the optimum.
    pub simulated: Vec<Simulated>,
    /// Residual evaluations used, over all passes.
    pub evaluations: usize,
    /// How the last optimisation pass ended.
    pub termination: String,
    /// Current residuals not counted (steps at the supply limit).
    pub excluded_residuals: usize,
}

/// The least-squares problem handed to the optimiser.
struct Problem<'a> {
    data: &'a Dataset,
    base: MotorParams,
    free: Vec<Param>,
    extras: Vec<Extra>,
    lo: Vec<f64>,
    hi: Vec<f64>,
    theta: DVector<f64>,
    scale_w: f64,
    scale_i: f64,
    residuals: Option<DVector<f64>>,
}

impl Problem<'_> {
    fn motor(&self, theta: &DVector<f64>) -> MotorParams {
        let mut m = self.base;
        for (j, p) in self.free.iter().enumerate() {
            p.set(&mut m, theta[j].exp());
        }
        m
    }

    fn effects(&self, theta: &DVector<f64>) -> Effects {
        let mut e = Effects::default();
        for (j, x) in self.extras.iter().enumerate() {
            x.set(&mut e, theta[self.free.len() + j] * x.scale());
        }
        e
    }

    fn n_residuals(&self) -> usize {
        self.data.series.iter().map(|s| 2 * (s.len() - 1)).sum()
    }

    fn residuals_at(&self, theta: &DVector<f64>) -> DVector<f64> {
        let m = self.n_residuals();
        let Some(sim) = simulate_with(self.data, &self.motor(theta), &self.effects(theta)) else {
            // A rejected region: a huge finite residual makes the optimiser step back.
            return DVector::from_element(m, 1e12);
        };
        let mut r = DVector::zeros(m);
        let mut row = 0;
        for (s, y) in self.data.series.iter().zip(&sim) {
            for k in 1..s.len() {
                r[row] = (y.speed_rad_s[k] - s.speed_rad_s[k]) / self.scale_w;
                r[row + 1] = (y.current_a[k] - s.current_a[k]) / self.scale_i;
                row += 2;
            }
        }
        r
    }

    fn jacobian_at(&self, theta: &DVector<f64>) -> DMatrix<f64> {
        let m = self.n_residuals();
        let mut jac = DMatrix::zeros(m, theta.len());
        for j in 0..theta.len() {
            let mut tp = theta.clone();
            let mut tm = theta.clone();
            tp[j] += JACOBIAN_STEP;
            tm[j] -= JACOBIAN_STEP;
            let col = (self.residuals_at(&tp) - self.residuals_at(&tm)) / (2.0 * JACOBIAN_STEP);
            jac.set_column(j, &col);
        }
        jac
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for Problem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, x: &DVector<f64>) {
        let mut t = x.clone();
        for j in 0..t.len() {
            t[j] = t[j].clamp(self.lo[j], self.hi[j]);
        }
        self.residuals = Some(self.residuals_at(&t));
        self.theta = t;
    }

    fn params(&self) -> DVector<f64> {
        self.theta.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        self.residuals.clone()
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        Some(self.jacobian_at(&self.theta))
    }
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    if n == 0 {
        0.0
    } else {
        (s / n as f64).sqrt()
    }
}

/// Refines `start` (fixed parameters already written in) by the output-error fit.
pub fn fit(
    data: &Dataset,
    start: MotorParams,
    fixed: &Fixed,
    extras: &[Extra],
) -> Result<NonlinearFit, IdentifyError> {
    let free = fixed.free();
    if free.is_empty() {
        return Err(IdentifyError::NothingFree);
    }
    let start = fixed.apply(start);
    let theta0 = DVector::from_iterator(
        free.len() + extras.len(),
        free.iter()
            .map(|p| {
                let v = p.get(&start);
                // b can start at 0 (no friction); the log needs a positive seed.
                if v > 0.0 {
                    v.ln()
                } else {
                    1e-9f64.ln()
                }
            })
            .chain(extras.iter().map(|_| 0.0)),
    );
    let (mut lo, mut hi): (Vec<f64>, Vec<f64>) = theta0
        .iter()
        .take(free.len())
        .map(|t| (t - LOG_BOX, t + LOG_BOX))
        .unzip();
    for x in extras {
        lo.push(x.bounds().0);
        hi.push(x.bounds().1);
    }
    let signal_w = rms(data
        .series
        .iter()
        .flat_map(|s| s.speed_rad_s.iter().copied()));
    let signal_i = rms(data.series.iter().flat_map(|s| s.current_a.iter().copied()));
    let floor_w = 1e-9 * signal_w.max(1e-9);
    let floor_i = 1e-9 * signal_i.max(1e-9);
    let mut problem = Problem {
        data,
        base: start,
        lo,
        hi,
        free: free.clone(),
        extras: extras.to_vec(),
        theta: theta0.clone(),
        scale_w: signal_w.max(floor_w),
        scale_i: signal_i.max(floor_i),
        residuals: None,
    };
    problem.set_params(&theta0);
    let mut evaluations = 0;
    let mut termination = String::new();
    for _pass in 0..PASSES {
        let (p, report) = LevenbergMarquardt::new().minimize(problem);
        problem = p;
        evaluations += report.number_of_evaluations;
        termination = format!("{:?}", report.termination);
        if !report.termination.was_successful()
            && !matches!(
                report.termination,
                levenberg_marquardt::TerminationReason::LostPatience
                    | levenberg_marquardt::TerminationReason::NoImprovementPossible(_)
            )
        {
            return Err(IdentifyError::FitFailed(format!(
                "Levenberg-Marquardt stopped: {termination}"
            )));
        }
        // Re-estimate the channel scales from the residuals in physical units.
        let theta = problem.theta.clone();
        let sim = simulate_with(data, &problem.motor(&theta), &problem.effects(&theta))
            .ok_or_else(|| IdentifyError::FitFailed("the fitted model does not simulate".into()))?;
        let (rw, ri) = channel_rms(data, &sim);
        let (new_w, new_i) = (rw.max(floor_w), ri.max(floor_i));
        let settled = ((new_w / problem.scale_w).ln().abs() < 0.01)
            && ((new_i / problem.scale_i).ln().abs() < 0.01);
        problem.scale_w = new_w;
        problem.scale_i = new_i;
        problem.set_params(&theta);
        if settled {
            break;
        }
    }
    let theta = problem.theta.clone();
    let params = problem.motor(&theta);
    if Param::ALL.iter().any(|p| !p.get(&params).is_finite()) {
        return Err(IdentifyError::FitFailed(format!(
            "non-finite parameters after the fit: {params:?}"
        )));
    }
    let effects = problem.effects(&theta);
    let simulated = simulate_with(data, &params, &effects)
        .ok_or_else(|| IdentifyError::FitFailed("the fitted model does not simulate".into()))?;
    Ok(NonlinearFit {
        params,
        jacobian: problem.jacobian_at(&theta),
        residuals: problem.residuals_at(&theta),
        free,
        extras: extras.to_vec(),
        effects,
        scale_speed_rad_s: problem.scale_w,
        scale_current_a: problem.scale_i,
        simulated,
        evaluations,
        termination,
        excluded_residuals: data
            .series
            .iter()
            .map(|s| {
                (0..s.len() - 1)
                    .filter(|&k| s.current_driven_step(k))
                    .count()
            })
            .sum(),
    })
}

/// How far `m`'s simulation is from the data, each channel relative to its signal's
/// RMS (infinite when it does not simulate): used to choose a start.
pub fn start_cost(data: &Dataset, m: &MotorParams) -> f64 {
    let Some(sim) = simulate(data, m) else {
        return f64::INFINITY;
    };
    let (ew, ei) = channel_rms(data, &sim);
    let sw = rms(data
        .series
        .iter()
        .flat_map(|s| s.speed_rad_s.iter().copied()))
    .max(1e-12);
    let si = rms(data.series.iter().flat_map(|s| s.current_a.iter().copied())).max(1e-12);
    let c = (ew / sw).powi(2) + (ei / si).powi(2);
    if c.is_finite() {
        c
    } else {
        f64::INFINITY
    }
}

/// RMS of simulated minus measured speed (rad/s) and current (A), over the samples
/// after each series' first (the current only where it was simulated, not at the
/// supply limit).
pub fn channel_rms(data: &Dataset, sim: &[Simulated]) -> (f64, f64) {
    let pairs = || data.series.iter().zip(sim);
    let w =
        rms(pairs()
            .flat_map(|(s, y)| (1..s.len()).map(move |k| y.speed_rad_s[k] - s.speed_rad_s[k])));
    let i = rms(pairs().flat_map(|(s, y)| {
        (1..s.len())
            .filter(move |&k| !s.current_driven_step(k - 1))
            .map(move |k| y.current_a[k] - s.current_a[k])
    }));
    (w, i)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::identify::testdata::{paper_like, synth, Noise};

    #[test]
    fn speed_filter_is_the_firmware_estimator() {
        // A fine encoder (no visible quantization) on the model's own angle: the
        // filtered simulation must match what the firmware's estimator reports.
        use hopbench_firmware::estimator::SpeedEstimator;
        let truth = paper_like();
        let mut d = synth(&truth, 5e-4, Noise::none(), 1);
        d.series[0].speed_estimate = crate::identify::SpeedEstimate::firmware(1);
        let raw = {
            let mut instant = d.clone();
            instant.series[0].speed_estimate = crate::identify::SpeedEstimate::INSTANT;
            simulate(&instant, &truth).unwrap()
        };
        let cpr = 1 << 22;
        let mut est = SpeedEstimator::new(cpr, 5e-4);
        let filtered = simulate(&d, &truth).unwrap();
        let mut angle = 0.0;
        let mut worst: f64 = 0.0;
        let w = &raw[0].speed_rad_s;
        for k in 0..w.len() {
            if k > 0 {
                angle += 0.5 * (w[k - 1] + w[k]) * 5e-4;
            }
            let count = (angle * cpr as f64 / std::f64::consts::TAU).floor() as i64 as i32;
            let e = est.update(count).speed_rad_s as f64;
            if k > 40 {
                worst = worst.max((e - filtered[0].speed_rad_s[k]).abs());
            }
        }
        assert!(
            worst < 0.05,
            "filter differs from the firmware estimator by {worst} rad/s"
        );
    }

    #[test]
    fn simulation_reproduces_noise_free_data() {
        let truth = paper_like();
        let d = synth(&truth, 5e-4, Noise::none(), 1);
        let sim = simulate(&d, &truth).unwrap();
        let (w, i) = channel_rms(&d, &sim);
        assert!(w < 1e-3 && i < 1e-5, "{w} {i}");
    }

    #[test]
    fn recovers_parameters_from_a_poor_start() {
        let truth = paper_like();
        let d = synth(&truth, 5e-4, Noise::bench(), 3);
        let mut start = truth;
        start.inertia_kg_m2 *= 1.6;
        start.friction_n_m_s *= 0.5;
        start.emf_constant_v_s_rad *= 0.8;
        start.resistance_ohm *= 1.3;
        start.inductance_h *= 2.0;
        let f = fit(&d, start, &Fixed::none(), &[]).unwrap();
        for p in [Param::J, Param::B, Param::K, Param::R] {
            let (e, t) = (p.get(&f.params), p.get(&truth));
            assert!(
                ((e - t) / t).abs() < 0.05,
                "{p}: {e} vs {t} ({})",
                f.termination
            );
        }
        assert_eq!(f.jacobian.ncols(), 5);
        assert_eq!(f.residuals.len(), f.jacobian.nrows());
    }

    #[test]
    fn fixed_parameters_stay_fixed() {
        let truth = paper_like();
        let d = synth(&truth, 5e-4, Noise::bench(), 4);
        let fixed = Fixed::none().with(Param::J, 5e-5).with(Param::L, 1e-3);
        let f = fit(&d, truth, &fixed, &[]).unwrap();
        assert_eq!(f.params.inertia_kg_m2, 5e-5);
        assert_eq!(f.params.inductance_h, 1e-3);
        assert_eq!(f.free, vec![Param::B, Param::K, Param::R]);
        assert!(matches!(
            fit(
                &d,
                truth,
                &fixed
                    .with(Param::B, 1.0)
                    .with(Param::K, 1.0)
                    .with(Param::R, 1.0),
                &[]
            ),
            Err(IdentifyError::NothingFree)
        ));
    }
}
