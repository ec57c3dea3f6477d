//! The leverage phase (hop2) driven by the measured braking response, then the flight.
//!
//! # Model
//! The robot pivots on its front spike. Let phi be its rotation since brake start, in
//! the direction that tips it over the spike, and J = I_p + m_p l^2 its inertia about
//! the spike. The centre of mass moves on a circle of radius l; its velocity makes the
//! angle `a = alpha - phi` with the surface and `alpha + beta - phi` with the horizontal
//! (hop8, deflected as in hop13). The flywheel's reaction torque is
//! `tau = -I_f d(omega)/dt`, taken from the measured speed; gravity's torque about the
//! spike is `m_p g l sin(alpha + beta - phi)` (hop3), so (hop2)
//!
//! `J phi'' = tau - m_p g l sin(alpha + beta - phi)`, with phi' >= 0 (a body at rest on
//! its face does not rotate backwards).
//!
//! # The torque estimate
//! The reaction torque is estimated from a local straight-line fit of the measured speed
//! ([`estimate_torque`]): at each sample, the least-squares slope of the speed over the
//! samples within [`TORQUE_WINDOW_FRACTION`] of the braking time on either side (at
//! least [`MIN_WINDOW_SAMPLES`]), the window clipped to the brake and not straddling
//! its measured end (where a ramp's torque drops to nothing). Why this estimator:
//! - finite differences of the speed over a few ms decide contact by noise: the speed
//!   estimate moves in steps of about 0.4 rad/s with about 1 rad/s of jitter, so a short
//!   window without a speed drop reads as no torque and a negative normal force;
//! - the current (`K i` less friction) would need the motor constant and friction the
//!   replay does not know for a given bench (identify fits them, with uncertainty), and
//!   a supply at its current limit or a bridge dead time breaks it;
//! - a Kalman/RTS smoother over speed and current needs the same motor model;
//! - a line fit needs no model, is unbiased for the constant torque of a ramp brake (the
//!   controlled response), and its noise falls with the window: with a window scaled to
//!   the brake the torque's resolution in time is a fixed share of the brake, the same
//!   share at which lift-off is to be located.
//!
//! Each fit also gives the slope's standard error from its residuals, so every torque
//! comes with its uncertainty `sigma_tau`, propagated into the normal force.
//!
//! The integration runs from brake start to the measured end of the brake (the flywheel
//! stopped), and the body's angular momentum `J phi'` is capped at the flywheel's own
//! `I_f omega_f`: the brake cannot hand the body more than the wheel had (speeds that
//! swing below zero after the stop, or noise, would).
//!
//! # Contact condition
//! Newton for the centre of mass, in the surface frame (x along the surface in the hop
//! direction, y along the outward normal), with N the spike's normal force and
//! friction holding the spike (no slip, as in the paper):
//! `m_p a_y = N - m_p g cos(beta)`. The acceleration of a point on a circle is the
//! tangential `l phi''` along the velocity (y component `l phi'' sin a`) plus the
//! centripetal `l phi'^2` towards the spike (y component `-l phi'^2 cos a`), so
//!
//! `N = m_p (l phi'' sin a - l phi'^2 cos a + g cos beta)`.
//!
//! The braking torque pushes the body into the ground through `phi''`; the rotation
//! asks for the centripetal pull `m_p l phi'^2`, which only a spike that can pull
//! could give. The spike leaves the ground where N would turn negative. Gravity is
//! tiny on Itokawa, so for a constant torque (phi' = phi'' t, phi = phi'' t^2 / 2) the
//! condition is `2 phi < tan(alpha - phi)`, nearly independent of the torque: the
//! closed form's assumption (the spike holds for the whole momentum transfer) breaks
//! once the deflection passes about 16 deg, i.e. for long brakes on steep slopes, and
//! for brakes whose torque falls off before the flywheel has stopped
//! ([`constant_torque_lift_off_rad`] solves it).
//!
//! Lift-off is declared only when N is negative beyond its own uncertainty (`N + k
//! sigma_N < 0`, k = [`LIFT_OFF_SIGMAS`]) and stays so for [`PERSISTENCE_FRACTION`] of the
//! braking time; the lift-off time is then where N crossed zero before that, and its
//! uncertainty `sigma_N / |dN/dt|` there is reported with `sigma_N`. The spike always
//! lets go once the torque falls at the stop; lift-off is *early* (the closed form's
//! assumption broken) when the body got less than [`EARLY_TRANSFER`] of the momentum.
//!
//! A torque that turns negative while the rotation is still slow (the centripetal
//! demand `l phi'^2 cos a` below gravity's `g cos beta`), as measurement noise or a
//! controller's first samples can make it, would rock the body back onto its face
//! rather than launch it: that is not counted as lift-off, the body keeps rotating
//! about the spike (or rests, phi' >= 0).
//!
//! After lift-off the internal torque only spins the body about its centre of mass, so
//! the launch is the centre of mass's velocity at lift-off, `l phi'`, at
//! `alpha + beta - phi` above the horizontal; the flight is ballistic (hop9).
use serde::{Deserialize, Serialize};

use super::closed_form::Landing;
use hopbench_model::params::Params;
use hopbench_recording::measurement::BrakeSample;

/// Half-width of the speed fit that estimates the torque, as a share of the braking time.
pub const TORQUE_WINDOW_FRACTION: f64 = 0.02;
/// Fewest samples on either side of the speed fit.
pub const MIN_WINDOW_SAMPLES: usize = 4;
/// How many standard deviations below zero the normal force must be for lift-off.
pub const LIFT_OFF_SIGMAS: f64 = 3.0;
/// How long, as a share of the braking time, the normal force must stay that far below
/// zero for lift-off.
pub const PERSISTENCE_FRACTION: f64 = 0.01;
/// How far past the measured end of the brake the torque is estimated, as a share of
/// the braking time: the measured end is extrapolated from the stop threshold, and the
/// torque's fall as the flywheel comes to rest (where the spike lets go) lies around it.
pub const TAIL_FRACTION: f64 = 0.25;
/// Share of the flywheel's momentum below which a lift-off counts as early. The spike
/// always lets go as the torque falls at the stop; a lift-off after 95 % of the momentum
/// was handed over launches within 5 % of the closed form's speed, so lands within
/// about 10 % of its distance (distance goes with the speed squared, 0.95^2 = 0.90):
/// the closed form's assumption then holds within the bench's tolerance.
pub const EARLY_TRANSFER: f64 = 0.95;

/// The leverage model's result for one braking response.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LeverageOutcome {
    /// Where the robot lands.
    pub landing: Landing,
    /// Time from brake start to lift-off, s.
    pub lift_off_s: f64,
    /// Standard uncertainty of the lift-off time, s (0 when the spike held to the end of
    /// the brake).
    pub lift_off_sigma_s: f64,
    /// Standard uncertainty of the normal force where lift-off was decided (or at the end
    /// of the brake), N.
    pub normal_force_sigma_n: f64,
    /// Body rotation at lift-off, deg.
    pub rotation_deg: f64,
    /// Share of the flywheel's angular momentum I_f omega_f in the body at lift-off
    /// (at most 1).
    pub transfer_fraction: f64,
    /// True when the spike left the ground before the brake had handed over
    /// [`EARLY_TRANSFER`] of the flywheel's momentum: the closed form's assumption broke
    /// at `lift_off_s`.
    pub lifted_off_early: bool,
}

/// The reaction torque on the body at one instant, with its uncertainty.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TorqueSample {
    /// Time since brake start, s.
    pub t_s: f64,
    /// Reaction torque on the body, N m (the flywheel's loss rate I_f (-d omega/dt)).
    pub torque_nm: f64,
    /// Standard uncertainty of the torque, N m.
    pub sigma_nm: f64,
    /// Standard uncertainty of the momentum handed over so far, I_f sigma_omega, N m s.
    pub momentum_sigma: f64,
}

/// Estimates the reaction torque `I_f (-d omega/dt)` at each sample of `window` up to
/// [`TAIL_FRACTION`] past the end of the brake `brake_time_s`, by local straight-line
/// fits of the speed (see the module documentation).
pub fn estimate_torque(
    window: &[BrakeSample],
    brake_time_s: f64,
    flywheel_inertia_kg_m2: f64,
) -> Vec<TorqueSample> {
    let end = window
        .iter()
        .position(|s| s.t_s > brake_time_s * (1.0 + TAIL_FRACTION))
        .unwrap_or(window.len());
    let w = &window[..end];
    let n = w.len();
    if n < 3 {
        return Vec::new();
    }
    let nominal_dt = (w[n - 1].t_s - w[0].t_s) / (n - 1) as f64;
    let half = (TORQUE_WINDOW_FRACTION * brake_time_s).max(MIN_WINDOW_SAMPLES as f64 * nominal_dt);
    // Prefix sums of t, y, t^2, t y, y^2 make each fit O(1).
    let mut p = vec![[0.0f64; 5]; n + 1];
    for (k, s) in w.iter().enumerate() {
        let (t, y) = (s.t_s, f64::from(s.speed_rad_s));
        let q = p[k];
        p[k + 1] = [q[0] + t, q[1] + y, q[2] + t * t, q[3] + t * y, q[4] + y * y];
    }
    // The fits do not straddle the measured end of the brake, where the torque drops
    // to nothing: those before it use samples up to it, those after it samples after it.
    let split = w.partition_point(|s| s.t_s <= brake_time_s);
    let (mut lo, mut hi) = (0usize, 0usize);
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let t = w[k].t_s;
        let (first, last) = if k < split {
            (0, split.max(1) - 1)
        } else {
            (split, n - 1)
        };
        lo = lo.max(first);
        while w[lo].t_s < t - half {
            lo += 1;
        }
        hi = hi.max(lo).min(last);
        while hi < last && w[hi + 1].t_s <= t + half {
            hi += 1;
        }
        let (a, b) = (lo, hi + 1);
        let m = (b - a) as f64;
        let sum = |i: usize| p[b][i] - p[a][i];
        let sxx = sum(2) - sum(0) * sum(0) / m;
        let sxy = sum(3) - sum(0) * sum(1) / m;
        let syy = sum(4) - sum(1) * sum(1) / m;
        let (slope, sigma_slope, sigma_y) = if m >= 3.0 && sxx > 0.0 {
            let slope = sxy / sxx;
            let rss = (syy - slope * sxy).max(0.0);
            let s2 = rss / (m - 2.0);
            (slope, (s2 / sxx).sqrt(), s2.sqrt())
        } else {
            (0.0, f64::INFINITY, f64::INFINITY)
        };
        out.push(TorqueSample {
            t_s: t,
            torque_nm: -flywheel_inertia_kg_m2 * slope,
            sigma_nm: flywheel_inertia_kg_m2 * sigma_slope,
            momentum_sigma: flywheel_inertia_kg_m2 * sigma_y,
        });
    }
    out
}

/// The deflection at which a constant torque lifts the spike off (gravity neglected):
/// the root of `2 phi = tan(alpha - phi)`, rad.
pub fn constant_torque_lift_off_rad(alpha_rad: f64) -> f64 {
    let f = |phi: f64| 2.0 * phi - (alpha_rad - phi).tan();
    let (mut lo, mut hi) = (0.0, alpha_rad);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if f(mid) < 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Integrates the leverage phase over `window` (samples from brake start, the first
/// being omega_f at t = 0) on a slope of `slope_deg`, then the flight. `brake_time_s`
/// is the measured braking time: the torque is estimated up to it
/// ([`estimate_torque`]), and lift-off before it is early.
///
/// Returns `None` for a window of fewer than three samples within the brake.
pub fn leverage(
    params: &Params,
    window: &[BrakeSample],
    slope_deg: f64,
    brake_time_s: f64,
) -> Option<LeverageOutcome> {
    let omega_f = f64::from(window.first()?.speed_rad_s);
    let torque = estimate_torque(window, brake_time_s, params.robot.flywheel_inertia_kg_m2);
    contact_phase(params, &torque, slope_deg, omega_f, brake_time_s)
}

/// The contact model integrated over a torque series (estimated from a recording, or a
/// plant's true torque with zero uncertainty), then the flight: lift-off where the
/// normal force turns negative beyond its uncertainty and stays so, or at the end of
/// the brake `brake_time_s`. `omega_f` bounds the momentum handed over.
///
/// Returns `None` for fewer than two torque samples.
pub fn contact_phase(
    params: &Params,
    torque: &[TorqueSample],
    slope_deg: f64,
    omega_f: f64,
    brake_time_s: f64,
) -> Option<LeverageOutcome> {
    if torque.len() < 2 {
        return None;
    }
    let r = &params.robot;
    let (i_f, m, l, g) = (
        r.flywheel_inertia_kg_m2,
        r.platform_mass_kg,
        r.spike_length_m,
        r.gravity_m_s2,
    );
    let j = r.pivot_inertia_kg_m2();
    let alpha = r.alpha_deg.to_radians();
    let beta = slope_deg.to_radians();
    let max_phi_dot = (i_f * omega_f / j).max(0.0);
    let gravity_torque = |phi: f64| m * g * l * (alpha + beta - phi).sin();
    let persistence = PERSISTENCE_FRACTION * brake_time_s;
    // Normal force per unit mass and its standard uncertainty at a state.
    let normal = |ts: &TorqueSample, phi: f64, phi_dot: f64| {
        let mut phi_ddot = (ts.torque_nm - gravity_torque(phi)) / j;
        let resting = phi_dot <= 0.0 && phi_ddot < 0.0;
        if resting {
            phi_ddot = 0.0;
        }
        let a = alpha - phi;
        let centripetal = l * phi_dot * phi_dot * a.cos();
        let n = l * phi_ddot * a.sin() - centripetal + g * beta.cos();
        let sigma_phi_dot = ts.momentum_sigma / j;
        let sigma = if resting {
            0.0
        } else {
            ((l * a.sin() * ts.sigma_nm / j).powi(2)
                + (2.0 * l * phi_dot * a.cos() * sigma_phi_dot).powi(2))
            .sqrt()
        };
        // A negative normal force counts only when the rotation's demand exceeds what
        // gravity alone holds (see the module documentation).
        if n < 0.0 && centripetal < g * beta.cos() {
            (f64::MIN_POSITIVE, sigma)
        } else {
            (n, sigma)
        }
    };
    /// The last zero crossing of the normal force, with the state there.
    #[derive(Clone, Copy)]
    struct Crossing {
        t: f64,
        phi: f64,
        phi_dot: f64,
        slope: f64,
        sigma: f64,
    }
    let (mut phi, mut phi_dot) = (0.0f64, 0.0f64);
    let (mut n_prev, sigma0) = normal(&torque[0], phi, phi_dot);
    let mut crossing: Option<Crossing> = None;
    let mut confirmed_since: Option<f64> = None;
    let mut end = (torque[0].t_s, phi, phi_dot, sigma0);
    let mut lift: Option<Crossing> = None;
    for k in 1..torque.len() {
        let (t0, t1) = (torque[k - 1].t_s, torque[k].t_s);
        let dt = t1 - t0;
        if dt <= 0.0 {
            continue;
        }
        // Trapezoidal torque over the step: the momentum handed over is its integral.
        let tau = 0.5 * (torque[k - 1].torque_nm + torque[k].torque_nm);
        let phi_ddot = (tau - gravity_torque(phi)) / j;
        let phi_dot_new = (phi_dot + phi_ddot * dt).clamp(0.0, max_phi_dot);
        let phi_new = phi + 0.5 * (phi_dot + phi_dot_new) * dt;
        let (n_now, sigma_now) = normal(&torque[k], phi_new, phi_dot_new);
        if n_now < 0.0 && n_prev >= 0.0 {
            let frac = (n_prev / (n_prev - n_now)).clamp(0.0, 1.0);
            crossing = Some(Crossing {
                t: t0 + frac * dt,
                phi: phi + frac * (phi_new - phi),
                phi_dot: phi_dot + frac * (phi_dot_new - phi_dot),
                slope: (n_now - n_prev) / dt,
                sigma: sigma_now,
            });
        } else if n_now >= 0.0 {
            crossing = None;
        }
        if n_now + LIFT_OFF_SIGMAS * sigma_now < 0.0 {
            let since = *confirmed_since.get_or_insert(t1);
            if t1 - since >= persistence {
                if let Some(c) = crossing {
                    lift = Some(c);
                    break;
                }
            }
        } else {
            confirmed_since = None;
        }
        phi = phi_new;
        phi_dot = phi_dot_new;
        n_prev = n_now;
        end = (t1, phi, phi_dot, sigma_now);
    }
    let (t_lift, phi_lift, phi_dot_lift, sigma_t, sigma_n) = match lift {
        Some(c) => {
            let sigma_t = if c.slope < 0.0 {
                c.sigma / -c.slope
            } else {
                f64::INFINITY
            };
            (c.t, c.phi, c.phi_dot, sigma_t, c.sigma)
        }
        None => (end.0, end.1, end.2, 0.0, end.3),
    };
    let landing = Landing::ballistic(l * phi_dot_lift, alpha + beta - phi_lift, g);
    let transfer_fraction = if omega_f > 0.0 {
        (j * phi_dot_lift / (i_f * omega_f)).min(1.0)
    } else {
        0.0
    };
    Some(LeverageOutcome {
        landing,
        lift_off_s: t_lift,
        lift_off_sigma_s: sigma_t,
        normal_force_sigma_n: m * sigma_n,
        rotation_deg: phi_lift.to_degrees(),
        transfer_fraction,
        lifted_off_early: lift.is_some() && transfer_fraction < EARLY_TRANSFER,
    })
}
