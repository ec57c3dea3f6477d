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
//! Each step uses the torque averaged over the sample interval,
//! `I_f (omega_{k-1} - omega_k) / dt_k`, so the angular momentum handed to the body is
//! exactly what the flywheel lost between samples.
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
//! for brakes whose torque falls off before the flywheel has stopped. For N the torque
//! is smoothed over about 5 ms (finite differences of a measured speed are noisy).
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
use serde::Serialize;

use super::closed_form::Landing;
use hopbench_model::params::Params;
use hopbench_recording::measurement::BrakeSample;

/// Half-width of the torque smoothing used for the contact condition, s.
pub const TORQUE_SMOOTHING_S: f64 = 0.0025;

/// The leverage model's result for one braking response.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LeverageOutcome {
    /// Where the robot lands.
    pub landing: Landing,
    /// Time from brake start to lift-off, s.
    pub lift_off_s: f64,
    /// Body rotation at lift-off, deg.
    pub rotation_deg: f64,
    /// Share of the flywheel's angular momentum I_f omega_f in the body at lift-off.
    pub transfer_fraction: f64,
    /// True when the spike left the ground before the brake ended: the closed form's
    /// assumption broke at `lift_off_s`.
    pub lifted_off_early: bool,
}

/// Integrates the leverage phase over `window` (samples from brake start, the first
/// being omega_f at t = 0) on a slope of `slope_deg`, then the flight. `brake_time_s`
/// is the measured braking time, used to say whether lift-off came early.
///
/// Returns `None` for a window of fewer than two samples.
pub fn leverage(
    params: &Params,
    window: &[BrakeSample],
    slope_deg: f64,
    brake_time_s: f64,
) -> Option<LeverageOutcome> {
    if window.len() < 2 {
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
    let omega_f = f64::from(window[0].speed_rad_s);
    let speed = |k: usize| f64::from(window[k].speed_rad_s);
    let nominal_dt = (window[window.len() - 1].t_s - window[0].t_s) / (window.len() - 1) as f64;
    let h = if nominal_dt > 0.0 {
        ((TORQUE_SMOOTHING_S / nominal_dt).round() as usize).max(1)
    } else {
        1
    };
    let n = window.len();
    let gravity_torque = |phi: f64| m * g * l * (alpha + beta - phi).sin();
    // Normal force per unit mass at sample k with state (phi, phi').
    let normal = |k: usize, phi: f64, phi_dot: f64| {
        let (a, b) = (k.saturating_sub(h), (k + h).min(n - 1));
        let span = window[b].t_s - window[a].t_s;
        let tau = if span > 0.0 {
            i_f * (speed(a) - speed(b)) / span
        } else {
            0.0
        };
        let mut phi_ddot = (tau - gravity_torque(phi)) / j;
        if phi_dot <= 0.0 && phi_ddot < 0.0 {
            phi_ddot = 0.0; // at rest on its face
        }
        let ang = alpha - phi;
        let centripetal = l * phi_dot * phi_dot * ang.cos();
        let n = l * phi_ddot * ang.sin() - centripetal + g * beta.cos();
        // A negative normal force counts as lift-off only when the rotation's demand
        // exceeds what gravity alone holds (see the module documentation).
        if n < 0.0 && centripetal < g * beta.cos() {
            f64::MIN_POSITIVE
        } else {
            n
        }
    };
    let (mut phi, mut phi_dot) = (0.0f64, 0.0f64);
    let mut n_prev = normal(0, phi, phi_dot);
    let mut lift = (window[n - 1].t_s, phi, phi_dot);
    for k in 1..n {
        let dt = window[k].t_s - window[k - 1].t_s;
        if dt <= 0.0 {
            continue;
        }
        let tau = i_f * (speed(k - 1) - speed(k)) / dt;
        let phi_ddot = (tau - gravity_torque(phi)) / j;
        let phi_dot_new = (phi_dot + phi_ddot * dt).max(0.0);
        let phi_new = phi + 0.5 * (phi_dot + phi_dot_new) * dt;
        let n_now = normal(k, phi_new, phi_dot_new);
        if n_now < 0.0 {
            let frac = if n_prev > n_now {
                (n_prev / (n_prev - n_now)).clamp(0.0, 1.0)
            } else {
                0.0
            };
            lift = (
                window[k - 1].t_s + frac * dt,
                phi + frac * (phi_new - phi),
                phi_dot + frac * (phi_dot_new - phi_dot),
            );
            break;
        }
        phi = phi_new;
        phi_dot = phi_dot_new;
        n_prev = n_now;
        lift = (window[k].t_s, phi, phi_dot);
    }
    let (t_lift, phi_lift, phi_dot_lift) = lift;
    let landing = Landing::ballistic(l * phi_dot_lift, alpha + beta - phi_lift, g);
    Some(LeverageOutcome {
        landing,
        lift_off_s: t_lift,
        rotation_deg: phi_lift.to_degrees(),
        transfer_fraction: j * phi_dot_lift / (i_f * omega_f),
        lifted_off_early: t_lift < brake_time_s - 1.5 * nominal_dt.max(0.0),
    })
}
