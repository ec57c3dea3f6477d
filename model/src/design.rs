//! Speed controller design by pole placement (dC15..dC21) and its closed-loop simulation.
//!
//! The law is u = -K x + G r. K comes from Ackermann's formula, for the discrete model
//! (Phi, Gamma) and for the continuous one (A, B); G from dC21 (discrete) or dC20
//! (continuous) so that the speed settles on the reference. Poles are given explicitly
//! (s- or z-plane) or derived from a 2 % settling time and an overshoot with the standard
//! second-order mapping zeta = -ln(OS)/sqrt(pi^2 + ln^2 OS), omega_n = 4/(zeta T_s);
//! an overshoot of 0 means critically damped (zeta = 1, a double pole at -4/T_s).
//!
//! With integral action ([`design_integral`]) the state is augmented with the
//! integral of the speed error, x_a = [omega, i, z], z[k+1] = z[k] + Ts (omega[k] -
//! r[k]), and the law is u = -K x - k_z z + G r. Three poles are placed:
//! - the dominant pair from the settling and overshoot targets, as above: the modes
//!   of the speed and the integrator;
//! - the third at the open-loop electrical pole, the eigenvalue of Phi with the
//!   smaller modulus ([`electrical_pole_z`]: z = 0.4819, s = -1460/s for the robot
//!   file's winding at 2 kHz), or at the pair's real part if a settling target
//!   faster than the winding puts that further in. Leaving the winding's mode where it
//!   is keeps the current gain small (k2 = +0.56 V/A for 0.1 s, 0 %, against the
//!   11.36 ohm winding): a third pole pulled in to the pair's real part needs
//!   k2 = -10.1 V/A, which nearly cancels the winding's resistance and multiplies the
//!   current sensor's noise about nine times in the held speed.
//!
//! K_a = [k1, k2, k_z] comes from Ackermann's formula on the augmented (3x3) model.
//! The reference enters through G and through the integrator, which puts a zero at
//! z = 1 - k_z Ts / G in the reference's response. The G of dC21 for [k1, k2]
//! ([`reference_gain_discrete`]: the nominal steady state then holds z = 0 and a ramp
//! is tracked without steady error) puts that zero near half the pair's rate, and the
//! step overshoots (4.4 % on the bench's 100 rad/s step, 14.5 % on one too small to
//! clip, for 0.1 s, 0 %): a linear loop that follows a ramp without lag must
//! overshoot a step, since the integral of its step error is zero. A G that puts the
//! zero on the pair's slower pole (k_z Ts / (1 - z_p) = 0.320) overshoots no step but
//! lags a ramp by its rate times 24 ms, which lengthens the bench's supply-limited
//! brakes by 0.06 s. G is therefore the largest in [0, G_dc21] whose step to
//! [`INTEGRAL_RULE_STEP_RAD_S`] from rest at the simulation's supply (with the
//! device's anti-windup) stays within the overshoot target
//! ([`integral_reference_gain`], a bisection on the design's own step simulation):
//! G = 0.4556 for 0.1 s, 0 %, whose step settles in 0.094 s without overshoot and
//! whose ramp lag is about 15 ms of the rate (a supply-limited brake 0.03 s longer
//! than with dC21's G, which the compensated planner's simulation of the loop plans
//! for). A step too small to clip overshoots by 1.5 % ([`Design::linear_step`]).
//! Where the rule's step does not clip (slower targets) that is the G whose zero
//! sits about on the pair. The rule's step is fixed: `design --step` changes the
//! figures printed, never the gains. The device's integral gain is `ki = k_z` (V per
//! rad), its integrator `-k_z z` in volts.
use nalgebra::{Complex, Matrix2, Matrix3, RowVector2, RowVector3, Vector2, Vector3};

/// A complex number (a pole).
pub type C64 = Complex<f64>;

/// Where the closed-loop poles come from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PoleSpec {
    /// From a 2 % settling time (s) and a percent overshoot (0 = critically damped).
    Response {
        /// 2 % settling time, s.
        settling_s: f64,
        /// Overshoot, percent, in [0, 100).
        overshoot_pct: f64,
    },
    /// Two s-plane poles (real, or a conjugate pair).
    S([C64; 2]),
    /// Two z-plane poles (real, or a conjugate pair).
    Z([C64; 2]),
}

/// The plant to design for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plant {
    /// Discrete state transition Phi.
    pub phi: Matrix2<f64>,
    /// Discrete input matrix Gamma.
    pub gamma: Vector2<f64>,
    /// Sample time, s.
    pub ts: f64,
    /// The continuous model (A, B) when known (not when Phi/Gamma were given by hand).
    pub continuous: Option<(Matrix2<f64>, Vector2<f64>)>,
}

/// What the step simulation does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimSpec {
    /// Reference speed of the step from rest, rad/s.
    pub step_rad_s: f64,
    /// Supply voltage: the controller output is clamped to +/- this, V.
    pub supply_v: f64,
    /// Simulated duration, s.
    pub duration_s: f64,
}

/// A designed controller with its simulated step response figures.
#[derive(Debug, Clone, PartialEq)]
pub struct Design {
    /// Discrete Phi used.
    pub phi: Matrix2<f64>,
    /// Discrete Gamma used.
    pub gamma: Vector2<f64>,
    /// Sample time, s.
    pub ts: f64,
    /// Discrete state-feedback gain K (Ackermann on Phi, Gamma).
    pub k: RowVector2<f64>,
    /// Discrete reference gain G (dC21).
    pub g: f64,
    /// Continuous gain (Ackermann on A, B), when the continuous model is known.
    pub k_continuous: Option<RowVector2<f64>>,
    /// Continuous reference gain (dC20), when the continuous model is known.
    pub g_continuous: Option<f64>,
    /// Closed-loop poles: eigenvalues of Phi - Gamma K.
    pub poles_z: [C64; 2],
    /// The same poles mapped to the s-plane, ln(z)/Ts.
    pub poles_s: [C64; 2],
    /// Simulated 2 % settling time of the saturated step response, s (None: never settles).
    pub settling_time_s: Option<f64>,
    /// Simulated overshoot, percent of the reference (0 when none).
    pub overshoot_pct: f64,
    /// Integral gain k_z, V per rad (0 without integral action).
    pub ki: f64,
    /// The third placed pole of an integral design in the z- and s-planes (the
    /// open-loop electrical pole, see the module docs; None without integral action).
    pub integral_pole: Option<(C64, C64)>,
    /// The dC21 reference gain of [k1, k2], the upper end of the integral design's
    /// search for G (None without integral action).
    pub g_dc21: Option<f64>,
    /// The integral design's linear (unsaturated) step with its G: how a step too
    /// small to clip responds (None without integral action).
    pub linear_step: Option<StepFigures>,
}

/// Settling time and overshoot of a simulated step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepFigures {
    /// 2 % settling time, s (None: never settles).
    pub settling_time_s: Option<f64>,
    /// Overshoot, percent of the reference (0 when none).
    pub overshoot_pct: f64,
}

/// A simulated closed-loop step response.
#[derive(Debug, Clone, PartialEq)]
pub struct StepResponse {
    /// Sample times, s.
    pub t: Vec<f64>,
    /// Flywheel speed, rad/s.
    pub omega: Vec<f64>,
    /// Motor current, A.
    pub current: Vec<f64>,
    /// Applied (saturated) voltage, V.
    pub voltage: Vec<f64>,
    /// 2 % settling time, s (None if still outside the band at the end).
    pub settling_time_s: Option<f64>,
    /// Overshoot in percent of the reference (0 when none).
    pub overshoot_pct: f64,
}

/// Why a design was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DesignError {
    /// Settling time not positive.
    #[error("settling time must be finite and > 0 s, got {0}")]
    BadSettling(f64),
    /// Overshoot outside [0, 100).
    #[error("overshoot must be in [0, 100) percent, got {0}")]
    BadOvershoot(f64),
    /// Poles that are neither real nor a conjugate pair give complex gains.
    #[error("poles {0} and {1} must both be real or a complex-conjugate pair")]
    NotConjugate(String, String),
    /// The controllability matrix is singular.
    #[error("the model is not controllable (controllability matrix is singular)")]
    Uncontrollable,
    /// dC20/dC21 divide by zero: the closed loop has a zero DC gain.
    #[error("the reference gain G is undefined: the closed loop has no DC gain")]
    NoDcGain,
    /// Bad simulation input.
    #[error("simulation {0} must be finite and > 0, got {1}")]
    BadSim(&'static str, f64),
}

/// Closed-loop s-plane poles for a 2 % settling time and an overshoot (see module docs).
pub fn poles_from_response(settling_s: f64, overshoot_pct: f64) -> Result<[C64; 2], DesignError> {
    if !(settling_s.is_finite() && settling_s > 0.0) {
        return Err(DesignError::BadSettling(settling_s));
    }
    if !(overshoot_pct.is_finite() && (0.0..100.0).contains(&overshoot_pct)) {
        return Err(DesignError::BadOvershoot(overshoot_pct));
    }
    let zeta = if overshoot_pct == 0.0 {
        1.0
    } else {
        let ln = (overshoot_pct / 100.0).ln();
        -ln / (std::f64::consts::PI.powi(2) + ln * ln).sqrt()
    };
    let wn = 4.0 / (zeta * settling_s);
    let re = -zeta * wn;
    let im = wn * (1.0 - zeta * zeta).max(0.0).sqrt();
    Ok([C64::new(re, im), C64::new(re, -im)])
}

/// Coefficients (a1, a0) of the real polynomial (x - p1)(x - p2) = x^2 + a1 x + a0.
fn char_poly(p: [C64; 2]) -> Result<(f64, f64), DesignError> {
    let sum = p[0] + p[1];
    let prod = p[0] * p[1];
    let scale = 1e-9 * (1.0 + p[0].norm() + p[1].norm()).powi(2);
    if sum.im.abs() > scale || prod.im.abs() > scale {
        return Err(DesignError::NotConjugate(fmt_c(p[0]), fmt_c(p[1])));
    }
    Ok((-sum.re, prod.re))
}

fn fmt_c(c: C64) -> String {
    format!("{}{:+}j", c.re, c.im)
}

/// Ackermann's formula: K = [0 1] [B, M B]^-1 phi_d(M), for x' = M x + B u (either
/// continuous (A, B) or discrete (Phi, Gamma)), placing the eigenvalues of M - B K.
pub fn ackermann(
    m: &Matrix2<f64>,
    b: &Vector2<f64>,
    poles: [C64; 2],
) -> Result<RowVector2<f64>, DesignError> {
    let (a1, a0) = char_poly(poles)?;
    let wc = Matrix2::from_columns(&[*b, m * b]);
    let wc_inv = wc.try_inverse().ok_or(DesignError::Uncontrollable)?;
    let phi_d = m * m + m * a1 + Matrix2::identity() * a0;
    Ok(RowVector2::new(0.0, 1.0) * wc_inv * phi_d)
}

/// Reference gain for discrete time, dC21: G = (H (I - Phi + Gamma K)^-1 Gamma)^-1, H = [1 0].
pub fn reference_gain_discrete(
    phi: &Matrix2<f64>,
    gamma: &Vector2<f64>,
    k: &RowVector2<f64>,
) -> Result<f64, DesignError> {
    let m = Matrix2::identity() - phi + gamma * k;
    let inv = m.try_inverse().ok_or(DesignError::NoDcGain)?;
    let dc = (inv * gamma)[0];
    if dc == 0.0 || !dc.is_finite() {
        return Err(DesignError::NoDcGain);
    }
    Ok(1.0 / dc)
}

/// Reference gain for continuous time, dC20: G = (C (-A + B K)^-1 B)^-1, C = [1 0].
pub fn reference_gain_continuous(
    a: &Matrix2<f64>,
    b: &Vector2<f64>,
    k: &RowVector2<f64>,
) -> Result<f64, DesignError> {
    let m = -a + b * k;
    let inv = m.try_inverse().ok_or(DesignError::NoDcGain)?;
    let dc = (inv * b)[0];
    if dc == 0.0 || !dc.is_finite() {
        return Err(DesignError::NoDcGain);
    }
    Ok(1.0 / dc)
}

/// Eigenvalues of a real 2x2 matrix, closed form.
pub fn eigenvalues(m: &Matrix2<f64>) -> [C64; 2] {
    let half_tr = m.trace() / 2.0;
    let disc = C64::new(half_tr * half_tr - m.determinant(), 0.0).sqrt();
    // Larger imaginary part first, so conjugate pairs print as +j then -j.
    let (p, q) = (C64::new(half_tr, 0.0) + disc, C64::new(half_tr, 0.0) - disc);
    [p, q]
}

/// Designs K and G for the plant and poles, and simulates the saturated step.
pub fn design(plant: &Plant, poles: &PoleSpec, sim: &SimSpec) -> Result<Design, DesignError> {
    let ts = plant.ts;
    if !(ts.is_finite() && ts > 0.0) {
        return Err(DesignError::BadSim("sample time", ts));
    }
    let (s_poles, z_poles) = pole_pair(poles, ts)?;
    let k = ackermann(&plant.phi, &plant.gamma, z_poles)?;
    let g = reference_gain_discrete(&plant.phi, &plant.gamma, &k)?;
    let (k_continuous, g_continuous) = match plant.continuous {
        Some((a, b)) => {
            let kc = ackermann(&a, &b, s_poles)?;
            let gc = reference_gain_continuous(&a, &b, &kc)?;
            (Some(kc), Some(gc))
        }
        None => (None, None),
    };
    let cl = plant.phi - plant.gamma * k;
    let poles_z = eigenvalues(&cl);
    let poles_s = poles_z.map(|z| z.ln() / ts);
    let resp = simulate_step(plant, &k, g, sim)?;
    Ok(Design {
        phi: plant.phi,
        gamma: plant.gamma,
        ts,
        k,
        g,
        k_continuous,
        g_continuous,
        poles_z,
        poles_s,
        settling_time_s: resp.settling_time_s,
        overshoot_pct: resp.overshoot_pct,
        ki: 0.0,
        integral_pole: None,
        g_dc21: None,
        linear_step: None,
    })
}

/// The closed-loop s- and z-plane poles a [`PoleSpec`] asks for.
fn pole_pair(poles: &PoleSpec, ts: f64) -> Result<([C64; 2], [C64; 2]), DesignError> {
    Ok(match *poles {
        PoleSpec::Response {
            settling_s,
            overshoot_pct,
        } => {
            let s = poles_from_response(settling_s, overshoot_pct)?;
            (s, s.map(|p| (p * ts).exp()))
        }
        PoleSpec::S(s) => (s, s.map(|p| (p * ts).exp())),
        PoleSpec::Z(z) => (z.map(|p| p.ln() / ts), z),
    })
}

/// The open-loop electrical pole of a discrete motor model: the eigenvalue of Phi
/// with the smaller modulus, when both are real (the winding's mode, much faster than
/// the mechanical one); `None` for a complex pair (no separate electrical mode).
pub fn electrical_pole_z(phi: &Matrix2<f64>) -> Option<f64> {
    let ev = eigenvalues(phi);
    if ev.iter().any(|z| z.im.abs() > 1e-12) {
        return None;
    }
    Some(if ev[0].re.abs() <= ev[1].re.abs() {
        ev[0].re
    } else {
        ev[1].re
    })
}

/// The third pole of the integral design, in the z-plane (see the module docs): the
/// open-loop electrical pole, or the dominant pair's real part (the slower pole's)
/// when that is faster or the plant has no real electrical mode.
pub fn integral_third_pole_z(plant: &Plant, dominant_s: [C64; 2]) -> f64 {
    let pair_re = (dominant_s[0].re.max(dominant_s[1].re) * plant.ts).exp();
    match electrical_pole_z(&plant.phi) {
        Some(z) if z.abs() < pair_re => z,
        _ => pair_re,
    }
}

/// The overshoot, percent, of a second-order step response with these two s-plane
/// poles and no zero: 0 for real poles, exp(-pi zeta / sqrt(1 - zeta^2)) for a
/// complex pair. The overshoot target of an integral design given explicit poles.
pub fn pair_overshoot_pct(pair_s: [C64; 2]) -> f64 {
    let p = pair_s[0];
    if p.im.abs() < 1e-12 || p.norm() == 0.0 {
        return 0.0;
    }
    let zeta = (-p.re / p.norm()).clamp(0.0, 1.0);
    if zeta >= 1.0 {
        return 0.0;
    }
    100.0 * (-std::f64::consts::PI * zeta / (1.0 - zeta * zeta).sqrt()).exp()
}

/// Overshoot, percentage points, by which the rule's step may exceed its target in
/// [`integral_reference_gain`]: room for the simulation's rounding, far below what a
/// plot or a recording shows.
pub const OVERSHOOT_SLACK_PCT: f64 = 1e-6;

/// The step the integral design's rule for G holds to the targets, rad/s from rest
/// (at the simulation's supply): the bench's own design step (the gains the bench
/// configures, `experiment::controller_gains`, and the selftest's closed-loop step).
/// Fixed, so that `design --step` changes the figures printed, never the gains.
pub const INTEGRAL_RULE_STEP_RAD_S: f64 = 100.0;

/// The integral design's reference gain (see the module docs): the largest G in
/// [0, `g_dc`] whose `step` with the law [k1, k2, ki] (the device's anti-windup)
/// overshoots by at most `overshoot_pct` (+ [`OVERSHOOT_SLACK_PCT`]), found by
/// bisection on [`simulate_step_integral`]. `g_dc` itself when its step already
/// meets the target; 0 when none does.
pub fn integral_reference_gain(
    plant: &Plant,
    k: &RowVector2<f64>,
    ki: f64,
    g_dc: f64,
    overshoot_pct: f64,
    step: &SimSpec,
) -> Result<f64, DesignError> {
    let meets = |g: f64| -> Result<bool, DesignError> {
        let r = simulate_step_integral(plant, k, g, ki, step)?;
        Ok(r.overshoot_pct <= overshoot_pct + OVERSHOOT_SLACK_PCT)
    };
    if g_dc <= 0.0 || meets(g_dc)? {
        return Ok(g_dc);
    }
    let (mut lo, mut hi) = (0.0, g_dc);
    if !meets(lo)? {
        return Ok(0.0);
    }
    // The overshoot grows with G (the reference's zero moves towards z = 1).
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if meets(mid)? {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Ok(lo)
}

/// The augmented discrete model of [`design_integral`]: Phi_a = [[Phi, 0], [Ts H, 1]],
/// Gamma_a = [Gamma; 0], H = [1 0].
pub fn augmented(plant: &Plant) -> (Matrix3<f64>, Vector3<f64>) {
    let p = &plant.phi;
    let phi = Matrix3::new(
        p[(0, 0)],
        p[(0, 1)],
        0.0,
        p[(1, 0)],
        p[(1, 1)],
        0.0,
        plant.ts,
        0.0,
        1.0,
    );
    (phi, Vector3::new(plant.gamma[0], plant.gamma[1], 0.0))
}

/// Ackermann's formula for three states: K = [0 0 1] [B, M B, M^2 B]^-1 phi_d(M),
/// placing the eigenvalues of M - B K at the dominant pair and a real pole.
pub fn ackermann3(
    m: &Matrix3<f64>,
    b: &Vector3<f64>,
    pair: [C64; 2],
    real: f64,
) -> Result<RowVector3<f64>, DesignError> {
    let (a1, a0) = char_poly(pair)?;
    // (x^2 + a1 x + a0)(x - real) = x^3 + c2 x^2 + c1 x + c0.
    let (c2, c1, c0) = (a1 - real, a0 - a1 * real, -a0 * real);
    let wc = Matrix3::from_columns(&[*b, m * b, m * m * b]);
    let wc_inv = wc.try_inverse().ok_or(DesignError::Uncontrollable)?;
    let i = Matrix3::identity();
    let phi_d = m * m * m + m * m * c2 + m * c1 + i * c0;
    Ok(RowVector3::new(0.0, 0.0, 1.0) * wc_inv * phi_d)
}

/// Designs the integral state feedback (see the module docs) for the plant and the
/// dominant poles, and simulates its saturated step with the device's anti-windup.
pub fn design_integral(
    plant: &Plant,
    poles: &PoleSpec,
    sim: &SimSpec,
) -> Result<Design, DesignError> {
    let ts = plant.ts;
    if !(ts.is_finite() && ts > 0.0) {
        return Err(DesignError::BadSim("sample time", ts));
    }
    let (s_poles, z_poles) = pole_pair(poles, ts)?;
    let z3 = integral_third_pole_z(plant, s_poles);
    let (phi_a, gamma_a) = augmented(plant);
    let ka = ackermann3(&phi_a, &gamma_a, z_poles, z3)?;
    let k = RowVector2::new(ka[0], ka[1]);
    let g_dc = reference_gain_discrete(&plant.phi, &plant.gamma, &k)?;
    let target_pct = match *poles {
        PoleSpec::Response { overshoot_pct, .. } => overshoot_pct,
        _ => pair_overshoot_pct(s_poles),
    };
    // Long enough for the slower dominant mode to die out (e^-20).
    let slow = -s_poles[0].re.max(s_poles[1].re);
    let horizon = if slow > 0.0 { 20.0 / slow } else { 1.0 };
    let rule_step = SimSpec {
        step_rad_s: INTEGRAL_RULE_STEP_RAD_S,
        supply_v: sim.supply_v,
        duration_s: horizon.min(60.0),
    };
    let g = integral_reference_gain(plant, &k, ka[2], g_dc, target_pct, &rule_step)?;
    let cl = phi_a - gamma_a * ka;
    let ev = cl.complex_eigenvalues();
    // The two eigenvalues nearest the placed pair, conjugate-first as `eigenvalues`.
    let mut found: Vec<C64> = ev.iter().copied().collect();
    found.sort_by(|a, b| {
        let da = (a - z_poles[0]).norm().min((a - z_poles[1]).norm());
        let db = (b - z_poles[0]).norm().min((b - z_poles[1]).norm());
        da.total_cmp(&db)
    });
    let mut pair = [found[0], found[1]];
    if pair[0].im < pair[1].im {
        pair.swap(0, 1);
    }
    let third = found[2];
    let resp = simulate_step_integral(plant, &k, g, ka[2], sim)?;
    let linear = simulate_step_integral(
        plant,
        &k,
        g,
        ka[2],
        &SimSpec {
            step_rad_s: 1.0,
            supply_v: f64::MAX,
            duration_s: horizon.min(60.0),
        },
    )?;
    Ok(Design {
        phi: plant.phi,
        gamma: plant.gamma,
        ts,
        k,
        g,
        k_continuous: None,
        g_continuous: None,
        poles_z: pair,
        poles_s: pair.map(|z| z.ln() / ts),
        settling_time_s: resp.settling_time_s,
        overshoot_pct: resp.overshoot_pct,
        ki: ka[2],
        integral_pole: Some((third, third.ln() / ts)),
        g_dc21: Some(g_dc),
        linear_step: Some(StepFigures {
            settling_time_s: linear.settling_time_s,
            overshoot_pct: linear.overshoot_pct,
        }),
    })
}

/// [`simulate_step`] with the integrator: u = sat(-K x + G r + v_z), v_z += k_z Ts
/// (r - omega) unless the voltage is clipped in the direction of the step (the
/// device's conditional integration).
pub fn simulate_step_integral(
    plant: &Plant,
    k: &RowVector2<f64>,
    g: f64,
    ki: f64,
    sim: &SimSpec,
) -> Result<StepResponse, DesignError> {
    run_step(plant, sim, |x, vz, r| {
        let wanted = -(k * x)[0] + g * r + *vz;
        let u = wanted.clamp(-sim.supply_v, sim.supply_v);
        let step = ki * plant.ts * (r - x[0]);
        let held = (step > 0.0 && u < wanted) || (step < 0.0 && u > wanted);
        if !held {
            *vz += step;
        }
        u
    })
}

/// Runs the discrete loop from rest with a constant reference and scores the step.
fn run_step(
    plant: &Plant,
    sim: &SimSpec,
    mut law: impl FnMut(&Vector2<f64>, &mut f64, f64) -> f64,
) -> Result<StepResponse, DesignError> {
    for (name, v) in [
        ("step", sim.step_rad_s),
        ("supply voltage", sim.supply_v),
        ("duration", sim.duration_s),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(DesignError::BadSim(name, v));
        }
    }
    let n = (sim.duration_s / plant.ts).ceil() as usize + 1;
    let r = sim.step_rad_s;
    let mut x = Vector2::zeros();
    let mut vz = 0.0;
    let mut out = StepResponse {
        t: Vec::with_capacity(n),
        omega: Vec::with_capacity(n),
        current: Vec::with_capacity(n),
        voltage: Vec::with_capacity(n),
        settling_time_s: None,
        overshoot_pct: 0.0,
    };
    for i in 0..n {
        let u = law(&x, &mut vz, r);
        out.t.push(i as f64 * plant.ts);
        out.omega.push(x[0]);
        out.current.push(x[1]);
        out.voltage.push(u);
        x = plant.phi * x + plant.gamma * u;
    }
    let band = 0.02 * r.abs();
    let last_out = out.omega.iter().rposition(|y| (y - r).abs() > band);
    out.settling_time_s = match last_out {
        None => Some(0.0),
        Some(i) if i + 1 < n => Some(out.t[i + 1]),
        Some(_) => None,
    };
    let peak = out.omega.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    out.overshoot_pct = ((peak - r) / r * 100.0).max(0.0);
    Ok(out)
}

/// Simulates the discrete closed loop u = sat(-K x + G r) from rest with a constant
/// reference, the voltage clamped at +/- the supply.
pub fn simulate_step(
    plant: &Plant,
    k: &RowVector2<f64>,
    g: f64,
    sim: &SimSpec,
) -> Result<StepResponse, DesignError> {
    run_step(plant, sim, |x, _, r| {
        (-(k * x)[0] + g * r).clamp(-sim.supply_v, sim.supply_v)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motor::MotorModel;
    use crate::params::Params;

    fn paper_printed() -> Plant {
        Plant {
            phi: Matrix2::new(0.9992, 0.5821, -0.0012, 0.7242),
            gamma: Vector2::new(0.0090, 0.0252),
            ts: 5e-4,
            continuous: None,
        }
    }

    fn sim() -> SimSpec {
        SimSpec {
            step_rad_s: 300.0,
            supply_v: 24.0,
            duration_s: 1.0,
        }
    }

    /// The integral design for the bench's targets (0.1 s settling, no overshoot).
    fn bench_targets_integral(plant: &Plant) -> Design {
        design_integral(
            plant,
            &PoleSpec::Response {
                settling_s: 0.1,
                overshoot_pct: 0.0,
            },
            &sim(),
        )
        .unwrap()
    }

    #[test]
    fn printed_k_from_printed_matrices() {
        let s = [C64::new(-38.85, 12.59), C64::new(-38.85, -12.59)];
        let d = design(&paper_printed(), &PoleSpec::S(s), &sim()).unwrap();
        assert!((d.k[0] - (-0.0246)).abs() < 1e-3, "{}", d.k);
        assert!((d.k[1] - (-9.4392)).abs() < 1e-3, "{}", d.k);
        // The paper's dC21 (section "State Feedback by Pole Placement") evaluated on
        // its printed canonD1 matrices and these gains gives G = 0.0238 (the paper
        // prints 0.0229).
        assert!((d.g - 0.0238).abs() < 5e-5, "{}", d.g);
    }

    #[test]
    fn placed_poles_are_the_closed_loop_eigenvalues() {
        let p = Params::default_paper();
        let m = MotorModel::new(p.motor);
        let dz = m.discretize(5e-4).unwrap();
        let plant = Plant {
            phi: dz.phi,
            gamma: dz.gamma,
            ts: dz.ts,
            continuous: Some(m.continuous()),
        };
        let want = [C64::new(-38.85, 12.59), C64::new(-38.85, -12.59)];
        let d = design(&plant, &PoleSpec::S(want), &sim()).unwrap();
        for (got, w) in d.poles_s.iter().zip(want) {
            assert!((got - w).norm() < 1e-6, "{got} vs {w}");
        }
        // Continuous design: eigenvalues of A - B Kc.
        let (a, b) = plant.continuous.unwrap();
        let ev = eigenvalues(&(a - b * d.k_continuous.unwrap()));
        for (got, w) in ev.iter().zip(want) {
            assert!((got - w).norm() < 1e-6, "{got} vs {w}");
        }
        // Unit DC gain of both closed loops.
        let gc = d.g_continuous.unwrap();
        let dc_c = -((a - b * d.k_continuous.unwrap()).try_inverse().unwrap() * b * gc)[0];
        assert!((dc_c - 1.0).abs() < 1e-9);
        let cl = plant.phi - plant.gamma * d.k;
        let dc_d = ((Matrix2::identity() - cl).try_inverse().unwrap() * plant.gamma * d.g)[0];
        assert!((dc_d - 1.0).abs() < 1e-9);
    }

    #[test]
    fn response_mapping() {
        let p = poles_from_response(0.1, 0.0).unwrap();
        assert_eq!(p[0], C64::new(-40.0, 0.0));
        assert_eq!(p[1], C64::new(-40.0, 0.0));
        let p = poles_from_response(0.1, 10.0).unwrap();
        let zeta = -p[0].re / p[0].norm();
        let os = (-std::f64::consts::PI * zeta / (1.0 - zeta * zeta).sqrt()).exp();
        assert!((os - 0.1).abs() < 1e-12);
        assert!((4.0 / -p[0].re - 0.1).abs() < 1e-12);
        assert!(poles_from_response(0.0, 0.0).is_err());
        assert!(poles_from_response(0.1, -1.0).is_err());
        assert!(poles_from_response(0.1, 100.0).is_err());
    }

    #[test]
    fn simulation_settles_without_overshoot_when_critically_damped() {
        let p = Params::default_paper();
        let m = MotorModel::new(p.motor);
        let dz = m.discretize(5e-4).unwrap();
        let plant = Plant {
            phi: dz.phi,
            gamma: dz.gamma,
            ts: dz.ts,
            continuous: None,
        };
        let poles = PoleSpec::Response {
            settling_s: 0.1,
            overshoot_pct: 0.0,
        };
        // A step small enough that the voltage never saturates: the linear response.
        let small = SimSpec {
            step_rad_s: 50.0,
            ..sim()
        };
        let d = design(&plant, &poles, &small).unwrap();
        let resp = simulate_step(&plant, &d.k, d.g, &small).unwrap();
        assert!(resp.voltage.iter().all(|v| v.abs() < 24.0));
        assert!(d.overshoot_pct < 1e-6, "{}", d.overshoot_pct);
        // Critically damped second order: 2 % settling at about 5.83 / omega_n.
        let st = d.settling_time_s.unwrap();
        assert!((st - 5.834 / 40.0).abs() < 0.01, "{st}");
    }

    #[test]
    fn saturation_clamps_voltage_and_slows_the_step() {
        let p = Params::default_paper();
        let m = MotorModel::new(p.motor);
        let dz = m.discretize(5e-4).unwrap();
        let plant = Plant {
            phi: dz.phi,
            gamma: dz.gamma,
            ts: dz.ts,
            continuous: None,
        };
        let s = poles_from_response(0.02, 5.0).unwrap();
        let k = ackermann(&plant.phi, &plant.gamma, s.map(|p| (p * 5e-4).exp())).unwrap();
        let g = reference_gain_discrete(&plant.phi, &plant.gamma, &k).unwrap();
        let fast = simulate_step(
            &plant,
            &k,
            g,
            &SimSpec {
                supply_v: 1e6,
                ..sim()
            },
        )
        .unwrap();
        let sat = simulate_step(&plant, &k, g, &sim()).unwrap();
        assert!(sat.voltage.iter().all(|v| v.abs() <= 24.0));
        assert!(fast.voltage.iter().any(|v| v.abs() > 24.0));
        assert!(sat.settling_time_s.unwrap() > fast.settling_time_s.unwrap());
    }

    fn paper_plant() -> Plant {
        let p = Params::default_paper();
        let m = MotorModel::new(p.motor);
        let dz = m.discretize(5e-4).unwrap();
        Plant {
            phi: dz.phi,
            gamma: dz.gamma,
            ts: dz.ts,
            continuous: Some(m.continuous()),
        }
    }

    #[test]
    fn integral_design_places_the_pair_and_leaves_the_electrical_pole() {
        let plant = paper_plant();
        let el = electrical_pole_z(&plant.phi).unwrap();
        // The winding's open-loop mode: about -R / L = -1466/s at 2 kHz.
        assert!((el - 0.4819).abs() < 1e-4, "{el}");
        for (ts, os) in [(0.1, 0.0), (0.1, 5.0), (0.2, 0.0)] {
            let poles = PoleSpec::Response {
                settling_s: ts,
                overshoot_pct: os,
            };
            let d = design_integral(&plant, &poles, &sim()).unwrap();
            let s = poles_from_response(ts, os).unwrap();
            let (phi_a, gamma_a) = augmented(&plant);
            let ka = RowVector3::new(d.k[0], d.k[1], d.ki);
            let ev = (phi_a - gamma_a * ka).complex_eigenvalues();
            let want = [
                (s[0] * plant.ts).exp(),
                (s[1] * plant.ts).exp(),
                C64::new(el, 0.0),
            ];
            for w in want {
                assert!(
                    ev.iter().any(|e| (e - w).norm() < 1e-7),
                    "{w} not among {ev:?}"
                );
            }
            let (z3, s3) = d.integral_pole.unwrap();
            assert!((z3 - want[2]).norm() < 1e-7, "{z3}");
            assert!(
                (s3.re - (-1459.86)).abs() < 0.1 && s3.im.abs() < 1e-9,
                "{s3}"
            );
            // The current gain stays far from cancelling the winding's 11.36 ohm.
            let r = Params::default_paper().motor.resistance_ohm;
            assert!(d.k[1].abs() < 0.1 * r, "{ts} s {os} %: k2 = {}", d.k[1]);
        }
        // The figures the module docs give for the bench's targets.
        let d = bench_targets_integral(&plant);
        assert!((d.k[0] - 0.595).abs() < 1e-3, "{}", d.k);
        assert!((d.k[1] - 0.560).abs() < 1e-3, "{}", d.k);
        assert!((d.ki - 12.67).abs() < 1e-2, "{}", d.ki);
        assert!((d.g - 0.4556).abs() < 1e-3, "{}", d.g);
        assert!((d.g_dc21.unwrap() - 0.6488).abs() < 1e-3, "{:?}", d.g_dc21);
        // A step too small to clip overshoots a little: the rule holds the bench's
        // 100 rad/s step, which clips at 24 V, to the target.
        let l = d.linear_step.unwrap();
        assert!((l.overshoot_pct - 1.52).abs() < 0.01, "{l:?}");
        let st = l.settling_time_s.unwrap();
        assert!(st < 0.1, "{l:?}");
        // The plain design has no linear step of its own to report.
        assert_eq!(
            design(&plant, &PoleSpec::S([C64::new(-40.0, 0.0); 2]), &sim())
                .unwrap()
                .linear_step,
            None
        );
    }

    #[test]
    fn the_old_third_pole_rule_cancels_the_winding_resistance() {
        // The integrator's pole at the pair's real part, as the design placed it
        // before: the current gain then nearly cancels R, which is what amplified the
        // current sensor's noise.
        let plant = paper_plant();
        let s = poles_from_response(0.1, 0.0).unwrap();
        let (phi_a, gamma_a) = augmented(&plant);
        let z = s.map(|p| (p * plant.ts).exp());
        let ka = ackermann3(&phi_a, &gamma_a, z, z[0].re).unwrap();
        assert!(ka[1] < -9.0, "{ka}");
        assert!((integral_third_pole_z(&plant, s) - 0.4819).abs() < 1e-4);
        // A settling target faster than the winding: the pair's real part instead.
        let fast = poles_from_response(0.001, 0.0).unwrap();
        let z3 = integral_third_pole_z(&plant, fast);
        assert!((z3 - (fast[0].re * plant.ts).exp()).abs() < 1e-12, "{z3}");
    }

    #[test]
    fn integral_reference_gain_is_the_largest_whose_rule_step_meets_the_target() {
        let plant = paper_plant();
        let rule = SimSpec {
            step_rad_s: INTEGRAL_RULE_STEP_RAD_S,
            supply_v: 24.0,
            duration_s: 1.0,
        };
        for (ts, os) in [(0.1, 0.0), (0.1, 5.0), (0.2, 0.0)] {
            let poles = PoleSpec::Response {
                settling_s: ts,
                overshoot_pct: os,
            };
            // The printed simulation's step does not change the gains.
            let d = design_integral(&plant, &poles, &sim()).unwrap();
            let small = SimSpec {
                step_rad_s: 20.0,
                duration_s: 0.5,
                ..sim()
            };
            let d2 = design_integral(&plant, &poles, &small).unwrap();
            assert_eq!((d.k, d.g, d.ki), (d2.k, d2.g, d2.ki));
            let g_dc = d.g_dc21.unwrap();
            assert_eq!(
                g_dc,
                reference_gain_discrete(&plant.phi, &plant.gamma, &d.k).unwrap()
            );
            assert!(
                d.g > 0.0 && d.g < g_dc,
                "{ts} s {os} %: G {} of {g_dc}",
                d.g
            );
            let at = |g: f64| simulate_step_integral(&plant, &d.k, g, d.ki, &rule).unwrap();
            let step = at(d.g);
            assert!(
                step.overshoot_pct <= os + OVERSHOOT_SLACK_PCT,
                "{ts} s {os} %: {} %",
                step.overshoot_pct
            );
            // The settling target within the second-order mapping's approximation.
            let st = step.settling_time_s.expect("settles");
            assert!(st <= 1.05 * ts, "{ts} s {os} %: {st} s");
            // One percent more G overshoots the target; the dC21 gain far more.
            assert!(at(1.01 * d.g).overshoot_pct > os + OVERSHOOT_SLACK_PCT);
            assert!(
                at(g_dc).overshoot_pct > os + 1.0,
                "{}",
                at(g_dc).overshoot_pct
            );
            // Zero steady error on the step.
            let last = step.omega.last().unwrap();
            assert!((last - 100.0).abs() < 1e-4, "{last}");
        }
        // The bench's targets: G between the one that puts the reference's zero on
        // the pair (k_z Ts / (1 - z_p), where a step too small to clip would just not
        // overshoot) and dC21's.
        let d = bench_targets_integral(&plant);
        let zp = (-40.0 * plant.ts).exp();
        let g_zero = d.ki * plant.ts / (1.0 - zp);
        assert!(
            d.g > 1.3 * g_zero && d.g < 0.8 * d.g_dc21.unwrap(),
            "{} vs {g_zero}",
            d.g
        );
    }

    #[test]
    fn explicit_poles_take_the_pair_s_own_overshoot_as_the_target() {
        assert_eq!(pair_overshoot_pct([C64::new(-40.0, 0.0); 2]), 0.0);
        let s = poles_from_response(0.1, 10.0).unwrap();
        assert!((pair_overshoot_pct(s) - 10.0).abs() < 1e-9);
        let plant = paper_plant();
        let a = design_integral(&plant, &PoleSpec::S(s), &sim()).unwrap();
        let b = design_integral(
            &plant,
            &PoleSpec::Response {
                settling_s: 0.1,
                overshoot_pct: 10.0,
            },
            &sim(),
        )
        .unwrap();
        assert!((a.g - b.g).abs() < 1e-9 && (a.ki - b.ki).abs() < 1e-9);
    }

    #[test]
    fn integrator_does_not_wind_up_in_a_saturated_step() {
        let plant = paper_plant();
        let poles = PoleSpec::Response {
            settling_s: 0.1,
            overshoot_pct: 0.0,
        };
        let d = design_integral(
            &plant,
            &poles,
            &SimSpec {
                step_rad_s: 50.0,
                ..sim()
            },
        )
        .unwrap();
        // 400 rad/s from rest saturates the 24 V supply for most of the rise.
        let big = SimSpec {
            step_rad_s: 400.0,
            ..sim()
        };
        let r = simulate_step_integral(&plant, &d.k, d.g, d.ki, &big).unwrap();
        assert!(r.voltage.iter().filter(|v| **v >= 24.0).count() > 100);
        assert!(
            r.overshoot_pct <= d.overshoot_pct,
            "{} vs {}",
            r.overshoot_pct,
            d.overshoot_pct
        );
        // Without the anti-windup the same step overshoots far more.
        let mut x = Vector2::zeros();
        let mut vz = 0.0;
        let mut peak = 0.0f64;
        for _ in 0..2000 {
            let u = (-(d.k * x)[0] + d.g * 400.0 + vz).clamp(-24.0, 24.0);
            vz += d.ki * plant.ts * (400.0 - x[0]);
            x = plant.phi * x + plant.gamma * u;
            peak = peak.max(x[0]);
        }
        let unprotected_pct = (peak / 400.0 - 1.0) * 100.0;
        assert!(
            unprotected_pct > 5.0 * r.overshoot_pct && unprotected_pct > 5.0,
            "{unprotected_pct} % vs {} %",
            r.overshoot_pct
        );
    }

    #[test]
    fn non_conjugate_poles_are_refused() {
        let bad = PoleSpec::S([C64::new(-10.0, 1.0), C64::new(-20.0, 3.0)]);
        let err = design(&paper_printed(), &bad, &sim()).unwrap_err();
        assert!(matches!(err, DesignError::NotConjugate(..)), "{err}");
    }

    #[test]
    fn uncontrollable_model_is_refused() {
        let plant = Plant {
            phi: Matrix2::identity(),
            gamma: Vector2::new(1.0, 0.0),
            ..paper_printed()
        };
        let err = design(&plant, &PoleSpec::Z([C64::new(0.5, 0.0); 2]), &sim()).unwrap_err();
        assert_eq!(err, DesignError::Uncontrollable);
    }
}
