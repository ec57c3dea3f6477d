//! The paper's closed form applied to a measured braking response.
//!
//! A response (omega_f, dt) on slope beta goes through [`hopbench_model::hop::forward`]:
//! launch angle with deflection (hop13 with hop11), launch speed (hop7), distance
//! (hop9) and flight time.
use serde::{Deserialize, Serialize};

use hopbench_model::hop::{forward, BrakeSpec, HopError};
use hopbench_model::params::Params;

/// Where a launch lands, by either model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Landing {
    /// Launch angle above the horizontal, deg.
    pub launch_angle_deg: f64,
    /// Launch speed, m/s.
    pub launch_speed_m_s: f64,
    /// Horizontal distance, m.
    pub distance_m: f64,
    /// Flight time, s.
    pub flight_time_s: f64,
}

impl Landing {
    /// The ballistic flight over flat ground (hop9) of a launch at `speed` (m/s) and
    /// `angle_rad` above the horizontal under gravity `g` (m/s^2); used for launches
    /// the closed form does not describe (the leverage model's lift-off).
    pub fn ballistic(speed: f64, angle_rad: f64, g: f64) -> Landing {
        Landing {
            launch_angle_deg: angle_rad.to_degrees(),
            launch_speed_m_s: speed,
            distance_m: speed * speed * (2.0 * angle_rad).sin() / g,
            flight_time_s: 2.0 * speed * angle_rad.sin() / g,
        }
    }
}

/// The closed-form landing of a brake from `omega_f` (rad/s) lasting `dt` (s) on a
/// slope of `slope_deg`.
///
/// Errors: the model's refusal (a slope where the robot cannot stand, a brake so slow
/// it gives no launch).
pub fn closed_form(
    params: &Params,
    omega_f: f64,
    dt: f64,
    slope_deg: f64,
) -> Result<Landing, HopError> {
    let p = forward(params, omega_f, BrakeSpec::Time(dt), slope_deg)?;
    Ok(Landing {
        launch_angle_deg: p.launch_angle_deg,
        launch_speed_m_s: p.launch_speed_m_s,
        distance_m: p.distance_m,
        flight_time_s: p.flight_time_s,
    })
}
