//! The DC motor with its flywheel (dC10) and its zero-order-hold discretization.
//!
//! State x = [omega_f (rad/s), i (A)], input v (V), output y = omega_f:
//! A = [[-b/J, K/J], [-K/L, -R/L]], B = [0, 1/L]^T, C = [1, 0].
//! Matrices are nalgebra types: `Matrix2<f64>` (row-major indexing `m[(row, col)]`)
//! and `Vector2<f64>` (column vectors).
use nalgebra::{Matrix2, Matrix3, RowVector2, Vector2};

use super::params::MotorParams;

/// The continuous-time motor model dC10.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotorModel {
    /// The motor's parameters.
    pub params: MotorParams,
}

/// A zero-order-hold discretization x(k+1) = phi x(k) + gamma v(k).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Discrete {
    /// State transition Phi = exp(A Ts).
    pub phi: Matrix2<f64>,
    /// Input matrix Gamma = integral_0^Ts exp(A s) ds B.
    pub gamma: Vector2<f64>,
    /// Sample time Ts, s.
    pub ts: f64,
}

/// Why a discretization was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MotorError {
    /// The sample time is not a positive finite number.
    #[error("sample time must be finite and > 0 s, got {0}")]
    BadSampleTime(f64),
}

impl MotorModel {
    /// The model of a motor.
    pub fn new(params: MotorParams) -> MotorModel {
        MotorModel { params }
    }

    /// The continuous model (A, B) of dC10.
    pub fn continuous(&self) -> (Matrix2<f64>, Vector2<f64>) {
        let p = &self.params;
        let (j, b, k, l, r) = (
            p.inertia_kg_m2,
            p.friction_n_m_s,
            p.emf_constant_v_s_rad,
            p.inductance_h,
            p.resistance_ohm,
        );
        let a = Matrix2::new(-b / j, k / j, -k / l, -r / l);
        let bv = Vector2::new(0.0, 1.0 / l);
        (a, bv)
    }

    /// The output matrix C = [1, 0]: the speed is measured.
    pub fn output(&self) -> RowVector2<f64> {
        RowVector2::new(1.0, 0.0)
    }

    /// Zero-order-hold discretization at sample time `ts` (s): the matrix exponential
    /// of the augmented matrix [[A, B], [0, 0]] Ts, whose top blocks are Phi and Gamma.
    pub fn discretize(&self, ts: f64) -> Result<Discrete, MotorError> {
        if !(ts.is_finite() && ts > 0.0) {
            return Err(MotorError::BadSampleTime(ts));
        }
        let (a, b) = self.continuous();
        let mut m = Matrix3::zeros();
        m.fixed_view_mut::<2, 2>(0, 0).copy_from(&a);
        m.fixed_view_mut::<2, 1>(0, 2).copy_from(&b);
        let e = (m * ts).exp();
        Ok(Discrete {
            phi: e.fixed_view::<2, 2>(0, 0).into_owned(),
            gamma: e.fixed_view::<2, 1>(0, 2).into_owned(),
            ts,
        })
    }

    /// Steady-state speed for a constant voltage `v`: K v / (K^2 + R b), rad/s.
    pub fn steady_speed_rad_s(&self, v: f64) -> f64 {
        let p = &self.params;
        p.emf_constant_v_s_rad * v
            / (p.emf_constant_v_s_rad.powi(2) + p.resistance_ohm * p.friction_n_m_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Params;
    use nalgebra::Complex;

    /// Independent ZOH: eigen-decomposition of the 2x2 A in closed form.
    /// Phi = V diag(e^{l Ts}) V^-1 and Gamma = V diag((e^{l Ts} - 1)/l) V^-1 B.
    fn reference(a: Matrix2<f64>, b: Vector2<f64>, ts: f64) -> (Matrix2<f64>, Vector2<f64>) {
        type C = Complex<f64>;
        let tr = a.trace();
        let det = a.determinant();
        let disc = C::new(tr * tr / 4.0 - det, 0.0).sqrt();
        let l1 = C::new(tr / 2.0, 0.0) + disc;
        let l2 = C::new(tr / 2.0, 0.0) - disc;
        // Eigenvector for eigenvalue l: [a12, l - a11].
        let v = |l: C| [C::new(a[(0, 1)], 0.0), l - a[(0, 0)]];
        let (v1, v2) = (v(l1), v(l2));
        let dv = v1[0] * v2[1] - v2[0] * v1[1];
        let vinv = [[v2[1] / dv, -v2[0] / dv], [-v1[1] / dv, v1[0] / dv]];
        let vm = [[v1[0], v2[0]], [v1[1], v2[1]]];
        let f = |d: [C; 2]| {
            let mut out = Matrix2::zeros();
            for r in 0..2 {
                for c in 0..2 {
                    let mut s = C::new(0.0, 0.0);
                    for k in 0..2 {
                        s += vm[r][k] * d[k] * vinv[k][c];
                    }
                    out[(r, c)] = s.re;
                }
            }
            out
        };
        let phi = f([(l1 * ts).exp(), (l2 * ts).exp()]);
        let psi = f([((l1 * ts).exp() - 1.0) / l1, ((l2 * ts).exp() - 1.0) / l2]);
        (phi, psi * b)
    }

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs().max(1e-300)
    }

    #[test]
    fn zoh_matches_eigen_reference() {
        let m = MotorModel::new(Params::default_paper().motor);
        let (a, b) = m.continuous();
        for ts in [1e-5, 1e-4, 5e-4, 1e-3, 1e-2, 0.1] {
            let d = m.discretize(ts).unwrap();
            let (phi, gamma) = reference(a, b, ts);
            for i in 0..4 {
                assert!(
                    rel(d.phi[i], phi[i]) < 1e-9,
                    "ts {ts} phi[{i}] {} vs {}",
                    d.phi[i],
                    phi[i]
                );
            }
            for i in 0..2 {
                assert!(rel(d.gamma[i], gamma[i]) < 1e-9, "ts {ts} gamma[{i}]");
            }
        }
    }

    #[test]
    fn paper_motor_at_half_ms_is_not_the_printed_canon() {
        let m = MotorModel::new(Params::default_paper().motor);
        let d = m.discretize(5e-4).unwrap();
        // Rounded to 4 decimals as the paper prints: differs from its canonD1.
        assert!((d.phi[(0, 1)] - 0.4967).abs() < 1e-4, "{}", d.phi);
        assert!((d.phi[(1, 1)] - 0.4798).abs() < 1e-4, "{}", d.phi);
        assert!((d.gamma[1] - 0.0457).abs() < 1e-4, "{}", d.gamma);
    }

    #[test]
    fn bad_sample_time_is_refused() {
        let m = MotorModel::new(Params::default_paper().motor);
        assert_eq!(m.discretize(0.0), Err(MotorError::BadSampleTime(0.0)));
        assert!(m.discretize(f64::NAN).is_err());
    }

    #[test]
    fn dc_gain_matches_transfer_function() {
        // dC5 at s = 0: K / (R b + K^2); same as -C A^-1 B.
        let m = MotorModel::new(Params::default_paper().motor);
        let (a, b) = m.continuous();
        let g = -(m.output() * a.try_inverse().unwrap() * b)[0];
        assert!(rel(g, m.steady_speed_rad_s(1.0)) < 1e-12);
    }
}
