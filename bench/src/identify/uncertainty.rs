//! How well the data determine each parameter.
//!
//! At the optimum of [`super::nonlinear`] the scaled residual Jacobian J (columns:
//! ln of the free parameters) gives the covariance of the log-parameters,
//! `s^2 (J^T J)^-1` with `s^2 = SSR / (M - p)` the residual variance. The standard
//! error of ln p is the relative standard error of p; the 95 % interval is
//! `p exp(±1.96 se)`. J^T J is decomposed into eigen-directions: a direction whose
//! standard error exceeds [`POORLY_DETERMINED`] is a combination of parameters the
//! data cannot distinguish (e.g. L alone when the current settles within a sample, or
//! J with K when there is no electrical information). These figures assume white
//! measurement noise and a correct model.
use std::collections::BTreeMap;

use nalgebra::SymmetricEigen;
use serde::Serialize;

use hopbench_model::params::MotorParams;

use super::linear::LinearFit;
use super::nonlinear::{channel_rms, Extra, NonlinearFit, Simulated};
use super::{Dataset, Fixed, Param};

/// Relative standard error above which a parameter (or a direction) is reported as
/// poorly determined: its 95 % interval spans more than about ±20 %.
pub const POORLY_DETERMINED: f64 = 0.10;
/// Eigenvalue ratio below which J^T J is taken as singular in that direction.
const SINGULAR_RATIO: f64 = 1e-14;
/// 97.5 % quantile of the normal distribution.
const Z95: f64 = 1.959_964;

/// One parameter's estimate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ParamEstimate {
    /// Which parameter.
    pub param: Param,
    /// Its unit.
    pub unit: &'static str,
    /// Estimated (or fixed) value.
    pub value: f64,
    /// Whether it was held fixed.
    pub fixed: bool,
    /// Value from the linear start (before any fallback), for comparison.
    pub linear_start: f64,
    /// Standard error, same unit (`None` when fixed; huge when not determined).
    pub std_error: Option<f64>,
    /// Standard error relative to the value.
    pub relative_std_error: Option<f64>,
    /// 95 % confidence interval `[low, high]`.
    pub ci95: Option<[f64; 2]>,
    /// Whether the relative standard error is above [`POORLY_DETERMINED`].
    pub poorly_determined: bool,
}

/// A combination of log-parameters the data hardly constrain.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WeakDirection {
    /// Components of the unit direction in ln-parameter space (|c| >= 0.1 only).
    pub components: Vec<(Param, f64)>,
    /// Standard error along the direction (relative, as ln units); huge when the
    /// data carry no information on it at all.
    pub std_error: f64,
}

/// An effect beyond dC10, fitted on request.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EffectEstimate {
    /// Which effect.
    pub effect: Extra,
    /// Its name.
    pub name: &'static str,
    /// Its unit.
    pub unit: &'static str,
    /// Estimated value.
    pub value: f64,
    /// Standard error, same unit.
    pub std_error: f64,
}

/// What one series contributed.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SeriesSummary {
    /// The recording.
    pub source: String,
    /// Samples.
    pub samples: usize,
    /// Samples per phase.
    pub phases: BTreeMap<String, usize>,
    /// Nominal step, s.
    pub step_s: f64,
    /// Damage in the recording the fit spans (see [`super::Series::damage`]).
    pub damage: Vec<String>,
}

/// The result of an identification.
#[derive(Debug, Clone, Serialize)]
pub struct Identification {
    /// The identified motor (fixed parameters at their values).
    pub motor: MotorParams,
    /// Per-parameter estimates, in the order J, b, K, L, R.
    pub params: Vec<ParamEstimate>,
    /// RMS of simulated minus measured speed, rad/s.
    pub rms_speed_rad_s: f64,
    /// RMS of simulated minus measured current, A.
    pub rms_current_a: f64,
    /// Residual standard deviation of the scaled residuals (about 1 by construction).
    pub residual_sigma: f64,
    /// Residuals (2 per sample step) and free parameters.
    pub residuals: usize,
    /// Parameters the data cannot distinguish (relative standard error too large).
    pub poorly_determined: Vec<Param>,
    /// Directions of parameter space the data hardly constrain.
    pub weak_directions: Vec<WeakDirection>,
    /// Effects beyond dC10 that were fitted on request.
    pub effects: Vec<EffectEstimate>,
    /// Correlations of the free log-parameters, row by row in `free` order.
    pub correlation: Vec<Vec<f64>>,
    /// Free parameters.
    pub free: Vec<Param>,
    /// The linear stage.
    pub linear: LinearFit,
    /// Residual evaluations of the nonlinear stage.
    pub evaluations: usize,
    /// How the nonlinear stage ended.
    pub termination: String,
    /// Inputs.
    pub series: Vec<SeriesSummary>,
    /// Simulated response at the optimum, per series (for plots).
    #[serde(skip)]
    pub simulated: Vec<Simulated>,
}

impl Identification {
    /// The estimate of `p`.
    pub fn estimate(&self, p: Param) -> &ParamEstimate {
        self.params
            .iter()
            .find(|e| e.param == p)
            .expect("every parameter has an estimate")
    }
}

/// Standard errors, intervals and identifiability at the optimum.
pub fn analyse(
    data: &Dataset,
    fit: &NonlinearFit,
    linear: LinearFit,
    fixed: &Fixed,
) -> Identification {
    let p = fit.free.len();
    let p_all = fit.jacobian.ncols();
    let m = fit.residuals.len() - fit.excluded_residuals;
    let ssr = fit.residuals.norm_squared();
    let s2 = if m > p_all {
        ssr / (m - p_all) as f64
    } else {
        f64::INFINITY
    };
    let info = fit.jacobian.transpose() * &fit.jacobian;
    let eig = SymmetricEigen::new(info);
    let lmax = eig.eigenvalues.iter().fold(0.0f64, |a, &b| a.max(b));
    // Inverse eigenvalues; a singular direction gets the largest finite variance the
    // ratio allows, which is flagged like any other poorly determined one.
    let floor = (SINGULAR_RATIO * lmax).max(f64::MIN_POSITIVE);
    let inv: Vec<f64> = eig
        .eigenvalues
        .iter()
        .map(|&l| 1.0 / l.max(floor))
        .collect();
    let cov_full = nalgebra::DMatrix::from_fn(p_all, p_all, |a, b| {
        s2 * (0..p_all)
            .map(|k| eig.eigenvectors[(a, k)] * eig.eigenvectors[(b, k)] * inv[k])
            .sum::<f64>()
    });
    // The motor parameters' block, the extras marginalised out.
    let cov_m = cov_full.view((0, 0), (p, p)).into_owned();
    let cov: Vec<Vec<f64>> = (0..p)
        .map(|a| (0..p).map(|b| cov_m[(a, b)]).collect())
        .collect();
    let correlation = (0..p)
        .map(|a| {
            (0..p)
                .map(|b| {
                    let r = cov[a][b] / (cov[a][a] * cov[b][b]).sqrt();
                    if r.is_finite() {
                        r
                    } else {
                        f64::NAN
                    }
                })
                .collect()
        })
        .collect();
    let weak_eig = SymmetricEigen::new(cov_m);
    let mut weak_directions: Vec<WeakDirection> = (0..p)
        .filter_map(|k| {
            let se = weak_eig.eigenvalues[k].max(0.0).sqrt();
            (se.is_nan() || se > POORLY_DETERMINED).then(|| WeakDirection {
                components: (0..p)
                    .filter(|&j| weak_eig.eigenvectors[(j, k)].abs() >= 0.1)
                    .map(|j| (fit.free[j], weak_eig.eigenvectors[(j, k)]))
                    .collect(),
                std_error: se,
            })
        })
        .collect();
    let effects: Vec<EffectEstimate> = fit
        .extras
        .iter()
        .enumerate()
        .map(|(j, x)| EffectEstimate {
            effect: *x,
            name: x.name(),
            unit: x.unit(),
            value: x.get(&fit.effects),
            std_error: cov_full[(p + j, p + j)].max(0.0).sqrt() * x.scale(),
        })
        .collect();
    weak_directions.sort_by(|a, b| b.std_error.total_cmp(&a.std_error));
    let params: Vec<ParamEstimate> = Param::ALL
        .into_iter()
        .map(|q| {
            let value = q.get(&fit.params);
            let linear_start = q.get(&linear.raw);
            match fit.free.iter().position(|f| *f == q) {
                None => ParamEstimate {
                    param: q,
                    unit: q.unit(),
                    value: fixed.get(q).unwrap_or(value),
                    fixed: true,
                    linear_start,
                    std_error: None,
                    relative_std_error: None,
                    ci95: None,
                    poorly_determined: false,
                },
                Some(j) => {
                    let se_ln = cov[j][j].max(0.0).sqrt();
                    ParamEstimate {
                        param: q,
                        unit: q.unit(),
                        value,
                        fixed: false,
                        linear_start,
                        std_error: Some(value * se_ln),
                        relative_std_error: Some(se_ln),
                        ci95: Some([value * (-Z95 * se_ln).exp(), value * (Z95 * se_ln).exp()]),
                        poorly_determined: se_ln.is_nan() || se_ln > POORLY_DETERMINED,
                    }
                }
            }
        })
        .collect();
    let (rms_speed_rad_s, rms_current_a) = channel_rms(data, &fit.simulated);
    Identification {
        motor: fit.params,
        poorly_determined: params
            .iter()
            .filter(|e| e.poorly_determined)
            .map(|e| e.param)
            .collect(),
        params,
        rms_speed_rad_s,
        rms_current_a,
        residual_sigma: s2.sqrt(),
        residuals: m,
        weak_directions,
        effects,
        correlation,
        free: fit.free.clone(),
        linear,
        evaluations: fit.evaluations,
        termination: fit.termination.clone(),
        series: data
            .series
            .iter()
            .map(|s| SeriesSummary {
                source: s.source.clone(),
                samples: s.len(),
                phases: s.phase_counts(),
                step_s: s.step_s,
                damage: s.damage.clone(),
            })
            .collect(),
        simulated: fit.simulated.clone(),
    }
}

#[cfg(test)]
mod tests {
    use crate::identify::testdata::{paper_like, synth, Noise};
    use crate::identify::{identify, Fixed, IdentifyError, Options, Param};

    fn opts(fixed: Fixed) -> Options {
        Options {
            fixed,
            fallback: hopbench_model::params::Params::default_paper().motor,
            extras: vec![],
        }
    }

    #[test]
    fn recovers_j_b_k_r_within_5_percent_and_intervals_cover_the_truth() {
        let truth = paper_like();
        let d = synth(&truth, 5e-4, Noise::bench(), 11);
        let id = identify(&d, &opts(Fixed::none())).unwrap();
        for p in [Param::J, Param::B, Param::K, Param::R] {
            let e = id.estimate(p);
            let t = p.get(&truth);
            assert!(((e.value - t) / t).abs() < 0.05, "{p}: {} vs {t}", e.value);
            let [lo, hi] = e.ci95.unwrap();
            // 95 % intervals: allow a little slack for quantization.
            let (lo, hi) = (lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo));
            assert!(lo <= t && t <= hi, "{p}: {t} not in [{lo}, {hi}]");
            assert!(!e.poorly_determined, "{p}: {:?}", e.relative_std_error);
        }
        assert!(id.rms_speed_rad_s > 0.0 && id.rms_current_a > 0.0);
        assert!(
            (id.residual_sigma - 1.0).abs() < 0.05,
            "{}",
            id.residual_sigma
        );
    }

    #[test]
    fn l_is_poorly_determined_when_the_current_settles_within_a_sample() {
        // L/R = 0.05 ms against a 2 ms step: the current transient is invisible.
        let mut truth = paper_like();
        truth.inductance_h = truth.resistance_ohm * 5e-5;
        let d = synth(&truth, 2e-3, Noise::bench(), 12);
        let id = identify(&d, &opts(Fixed::none())).unwrap();
        assert!(
            id.poorly_determined.contains(&Param::L),
            "{:?}",
            id.estimate(Param::L)
        );
        assert!(
            id.weak_directions.iter().any(|w| w
                .components
                .iter()
                .any(|(p, c)| *p == Param::L && c.abs() > 0.9)),
            "{:?} {:?}",
            id.weak_directions,
            id.params
        );
        for p in [Param::J, Param::K, Param::R] {
            assert!(!id.poorly_determined.contains(&p), "{p}");
        }
    }

    #[test]
    fn fixing_j_tightens_the_others() {
        let truth = paper_like();
        let d = synth(&truth, 5e-4, Noise::bench(), 13);
        let free = identify(&d, &opts(Fixed::none())).unwrap();
        let fixed = identify(&d, &opts(Fixed::none().with(Param::J, truth.inertia_kg_m2))).unwrap();
        assert!(fixed.estimate(Param::J).fixed);
        for p in [Param::B, Param::K] {
            let a = free.estimate(p).relative_std_error.unwrap();
            let b = fixed.estimate(p).relative_std_error.unwrap();
            assert!(b < 0.9 * a, "{p}: fixed {b} vs free {a}");
        }
        for p in [Param::L, Param::R] {
            let a = free.estimate(p).relative_std_error.unwrap();
            let b = fixed.estimate(p).relative_std_error.unwrap();
            assert!(b <= a * 1.001, "{p}: fixed {b} vs free {a}");
        }
    }

    #[test]
    fn all_fixed_is_refused() {
        let truth = paper_like();
        let d = synth(&truth, 5e-4, Noise::none(), 1);
        let mut f = Fixed::none();
        for p in Param::ALL {
            f = f.with(p, p.get(&truth));
        }
        assert!(matches!(
            identify(&d, &opts(f)),
            Err(IdentifyError::NothingFree)
        ));
    }
}
