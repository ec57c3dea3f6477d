//! The linear start: least squares on the discretized equations.
//!
//! Over every nominal step k → k+1 (no lost sample between them, outputs on, current below the supply limit), the zero-order-hold
//! model x\[k+1\] = Phi x\[k\] + Gamma u\[k\] is rewritten as two regressions of the
//! increments,
//!
//! ```text
//! omega[k+1] - omega[k] = (Phi11 - 1) omega[k] + Phi12 i[k] + Gamma1 u[k]
//! i[k+1]     - i[k]     = Phi21 omega[k] + (Phi22 - 1) i[k] + Gamma2 u[k]
//! ```
//!
//! solved by SVD. Phi and Gamma are mapped back to continuous time exactly
//! (A = log(Phi)/Ts, B = (Phi - I)^-1 A Gamma) when Phi has distinct positive real
//! eigenvalues, and by the Euler approximation otherwise; A and B give L = 1/B2,
//! K = -A21 L, R = -A22 L, J = K/A12, b = -A11 J. When the current settles within a
//! step Phi22 is near 0 and that mapping is ill-conditioned, so a second candidate
//! regresses the continuous equations with difference quotients, the electrical one
//! solved for the voltage (u = R i + K omega + L di/dt, domega/dt = -b/J omega +
//! K/J i). Noise in the regressors biases both (errors in variables), so
//! [`super::identify`] starts [`super::nonlinear`] from whichever candidate (or the
//! robot file's motor) simulates closest to the data.
use std::collections::BTreeMap;

use nalgebra::{DMatrix, DVector, Matrix2, Vector2};
use serde::Serialize;

use hopbench_model::params::MotorParams;

use super::{Dataset, IdentifyError, Param};

/// Result of the linear stage.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LinearFit {
    /// Estimated Phi, row-major `[[p11, p12], [p21, p22]]`.
    pub phi: [[f64; 2]; 2],
    /// Estimated Gamma.
    pub gamma: [f64; 2],
    /// The sample step the regression used, s.
    pub step_s: f64,
    /// Steps used.
    pub steps: usize,
    /// Whether Phi could be mapped back exactly (matrix logarithm) rather than by Euler.
    pub exact_log: bool,
    /// Parameters from (Phi, Gamma); any may be non-physical (negative, not finite).
    pub raw: MotorParams,
    /// Parameters from the continuous equations with difference quotients (the
    /// electrical one solved for u); robust when the current settles within a step,
    /// where Phi22 is near 0 and the mapping of Phi is ill-conditioned.
    pub algebraic: MotorParams,
    /// RMS equation error of the speed increments, rad/s.
    pub rms_speed_increment: f64,
    /// RMS equation error of the current increments, A.
    pub rms_current_increment: f64,
}

impl LinearFit {
    /// The ZOH-mapped parameters, each replaced by `fallback`'s when it is not finite
    /// and > 0.
    pub fn params_or(&self, fallback: &MotorParams) -> MotorParams {
        physical_or(self.raw, fallback)
    }

    /// The algebraic-regression parameters, with the same fallback.
    pub fn algebraic_or(&self, fallback: &MotorParams) -> MotorParams {
        physical_or(self.algebraic, fallback)
    }

    /// Which parameters the linear stage could not give a physical value.
    pub fn non_physical(&self) -> Vec<Param> {
        Param::ALL
            .into_iter()
            .filter(|p| {
                let v = p.get(&self.raw);
                !(v.is_finite() && v > 0.0)
            })
            .collect()
    }
}

/// `m` with every parameter that is not finite and > 0 taken from `fallback`.
fn physical_or(mut m: MotorParams, fallback: &MotorParams) -> MotorParams {
    for p in Param::ALL {
        let v = p.get(&m);
        if !(v.is_finite() && v > 0.0) {
            p.set(&mut m, p.get(fallback));
        }
    }
    m
}

/// Fits Phi and Gamma to the nominal steps with the most common sample step.
pub fn fit(data: &Dataset) -> Result<LinearFit, IdentifyError> {
    // Group series by nominal step (µs); use the group with the most steps.
    let mut groups: BTreeMap<u64, usize> = BTreeMap::new();
    for s in &data.series {
        let n = (0..s.len().saturating_sub(1))
            .filter(|&k| s.is_nominal_step(k) && !s.outputs_off(k) && !s.current_driven_step(k))
            .count();
        *groups.entry((s.step_s * 1e6).round() as u64).or_default() += n;
    }
    let (step_us, n) = groups
        .iter()
        .max_by_key(|(_, n)| **n)
        .map(|(k, n)| (*k, *n))
        .ok_or(IdentifyError::NoData)?;
    if n < super::data::MIN_STEPS {
        return Err(IdentifyError::TooFewSamples {
            got: n,
            need: super::data::MIN_STEPS,
        });
    }
    let ts = step_us as f64 * 1e-6;
    let mut x = DMatrix::<f64>::zeros(n, 3);
    let mut dw = DVector::<f64>::zeros(n);
    let mut di = DVector::<f64>::zeros(n);
    let mut row = 0;
    for s in data
        .series
        .iter()
        .filter(|s| (s.step_s * 1e6).round() as u64 == step_us)
    {
        for k in (0..s.len() - 1)
            .filter(|&k| s.is_nominal_step(k) && !s.outputs_off(k) && !s.current_driven_step(k))
        {
            x[(row, 0)] = s.speed_rad_s[k];
            x[(row, 1)] = s.current_a[k];
            x[(row, 2)] = s.voltage_v[k];
            dw[row] = s.speed_rad_s[k + 1] - s.speed_rad_s[k];
            di[row] = s.current_a[k + 1] - s.current_a[k];
            row += 1;
        }
    }
    let bw = lstsq(&x, &dw)?;
    let bi = lstsq(&x, &di)?;
    let rms =
        |y: &DVector<f64>, beta: &DVector<f64>| ((y - &x * beta).norm_squared() / n as f64).sqrt();
    let phi = Matrix2::new(bw[0] + 1.0, bw[1], bi[0], bi[1] + 1.0);
    let gamma = Vector2::new(bw[2], bi[2]);
    let (a, b, exact_log) = to_continuous(&phi, &gamma, ts);
    let l = 1.0 / b[1];
    let k = -a[(1, 0)] * l;
    let r = -a[(1, 1)] * l;
    let j = k / a[(0, 1)];
    let bf = -a[(0, 0)] * j;
    // The continuous equations with difference quotients, electrical one solved for
    // the voltage: u = R i + K omega + L di/dt, domega/dt = -b/J omega + K/J i.
    let mut xe = DMatrix::<f64>::zeros(n, 3);
    let mut xm = DMatrix::<f64>::zeros(n, 2);
    for row in 0..n {
        xe[(row, 0)] = x[(row, 1)];
        xe[(row, 1)] = x[(row, 0)];
        xe[(row, 2)] = di[row] / ts;
        xm[(row, 0)] = x[(row, 0)];
        xm[(row, 1)] = x[(row, 1)];
    }
    let ue = lstsq(&xe, &x.column(2).into_owned())?;
    let me = lstsq(&xm, &(&dw / ts))?;
    let (r2, k2, l2) = (ue[0], ue[1], ue[2]);
    let j2 = k2 / me[1];
    Ok(LinearFit {
        phi: [[phi[(0, 0)], phi[(0, 1)]], [phi[(1, 0)], phi[(1, 1)]]],
        gamma: [gamma[0], gamma[1]],
        step_s: ts,
        steps: n,
        exact_log,
        raw: MotorParams {
            inertia_kg_m2: j,
            friction_n_m_s: bf,
            emf_constant_v_s_rad: k,
            inductance_h: l,
            resistance_ohm: r,
        },
        algebraic: MotorParams {
            inertia_kg_m2: j2,
            friction_n_m_s: -me[0] * j2,
            emf_constant_v_s_rad: k2,
            inductance_h: l2,
            resistance_ohm: r2,
        },
        rms_speed_increment: rms(&dw, &bw),
        rms_current_increment: rms(&di, &bi),
    })
}

/// Least squares by SVD, the columns scaled to unit RMS first so that the rank
/// decision does not depend on their units.
fn lstsq(x: &DMatrix<f64>, y: &DVector<f64>) -> Result<DVector<f64>, IdentifyError> {
    let n = x.nrows().max(1) as f64;
    let scale: Vec<f64> = (0..x.ncols())
        .map(|c| {
            let r = (x.column(c).norm_squared() / n).sqrt();
            if r > 0.0 {
                r
            } else {
                1.0
            }
        })
        .collect();
    let mut xs = x.clone();
    for (c, sc) in scale.iter().enumerate() {
        xs.column_mut(c).scale_mut(1.0 / sc);
    }
    let mut beta = xs
        .svd(true, true)
        .solve(y, 1e-10)
        .map_err(|e| IdentifyError::FitFailed(format!("linear least squares: {e}")))?;
    for (c, sc) in scale.iter().enumerate() {
        beta[c] /= sc;
    }
    Ok(beta)
}

/// (A, B) of a ZOH pair (Phi, Gamma) at step `ts`, and whether the exact matrix
/// logarithm was used (distinct positive real eigenvalues) instead of Euler.
fn to_continuous(
    phi: &Matrix2<f64>,
    gamma: &Vector2<f64>,
    ts: f64,
) -> (Matrix2<f64>, Vector2<f64>, bool) {
    let tr = phi.trace();
    let det = phi.determinant();
    let disc = tr * tr / 4.0 - det;
    if disc > 0.0 {
        let s = disc.sqrt();
        let (l1, l2) = (tr / 2.0 + s, tr / 2.0 - s);
        if l2 > 0.0 && (l1 - l2) > 1e-12 * l1 {
            let id = Matrix2::identity();
            let p1 = (phi - id * l2) / (l1 - l2);
            let p2 = (phi - id * l1) / (l2 - l1);
            let a = (p1 * l1.ln() + p2 * l2.ln()) / ts;
            if let Some(inv) = (phi - id).try_inverse() {
                return (a, inv * a * gamma, true);
            }
        }
    }
    ((phi - Matrix2::identity()) / ts, gamma / ts, false)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::identify::testdata::{paper_like, synth, Noise};
    use hopbench_model::motor::MotorModel;

    #[test]
    fn exact_on_noise_free_data() {
        let truth = paper_like();
        let d = synth(&truth, 5e-4, Noise::none(), 1);
        let f = fit(&d).unwrap();
        assert!(f.exact_log);
        let disc = MotorModel::new(truth).discretize(5e-4).unwrap();
        assert!((f.phi[1][1] - disc.phi[(1, 1)]).abs() < 1e-6, "{:?}", f.phi);
        for p in Param::ALL {
            let (e, t) = (p.get(&f.raw), p.get(&truth));
            assert!(((e - t) / t).abs() < 1e-4, "{p}: {e} vs {t}");
        }
    }

    #[test]
    fn noisy_data_still_gives_a_start_of_the_right_order() {
        let truth = paper_like();
        let d = synth(&truth, 5e-4, Noise::bench(), 2);
        let f = fit(&d).unwrap();
        let start = f.params_or(&truth);
        for p in [Param::J, Param::K, Param::R] {
            let (e, t) = (p.get(&start), p.get(&truth));
            assert!(e / t > 0.3 && e / t < 3.0, "{p}: {e} vs {t}");
        }
    }

    #[test]
    fn algebraic_candidate_holds_when_the_current_settles_within_a_step() {
        let mut truth = paper_like();
        truth.inductance_h = truth.resistance_ohm * 5e-5; // L/R = 0.05 ms, Ts = 2 ms
        let d = synth(&truth, 2e-3, Noise::bench(), 5);
        let f = fit(&d).unwrap();
        for p in [Param::K, Param::R, Param::J] {
            let (e, t) = (p.get(&f.algebraic), p.get(&truth));
            assert!(((e - t) / t).abs() < 0.1, "{p}: {e} vs {t}");
        }
    }

    #[test]
    fn non_physical_values_fall_back() {
        let truth = paper_like();
        let d = synth(&truth, 5e-4, Noise::none(), 1);
        let mut f = fit(&d).unwrap();
        f.raw.inductance_h = -1.0;
        f.raw.friction_n_m_s = f64::NAN;
        assert_eq!(f.non_physical(), vec![Param::B, Param::L]);
        let fb = hopbench_model::params::Params::default_paper().motor;
        let m = f.params_or(&fb);
        assert_eq!(m.inductance_h, fb.inductance_h);
        assert_eq!(m.friction_n_m_s, fb.friction_n_m_s);
        assert_eq!(m.resistance_ohm, f.raw.resistance_ohm);
    }
}
