//! Forward hop model: a braking response on a slope gives the launch and the landing.
//!
//! Launch speed v_h = eta omega_f l (hop7); with a braking time dt and torque
//! tau_bar dt = I_f omega_f (hop11) the launch angle is
//! theta_h = alpha + beta - eta I_f omega_f^2 / (2 tau_bar) = alpha + beta - eta omega_f dt / 2
//! (hop13); distance d_h = v_h^2 sin(2 theta_h) / g (hop9); flight time
//! T_f = 2 v_h sin(theta_h) / g. An instant brake gives theta_h = alpha + beta (hop8).
use super::params::Params;

/// How the flywheel is stopped.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BrakeSpec {
    /// Stopped in this many seconds (dt > 0; 0 means instant).
    Time(f64),
    /// Stopped by this average torque, N m (> 0).
    Torque(f64),
    /// Stopped at once: no deflection.
    Instant,
}

/// What a hop does, from the brake to the landing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HopPrediction {
    /// Flywheel speed when braking starts, rad/s.
    pub omega_f_rad_s: f64,
    /// Surface slope, degrees.
    pub slope_deg: f64,
    /// Braking time, s (0 when instant).
    pub brake_time_s: f64,
    /// Average braking torque, N m (None when instant).
    pub brake_torque_nm: Option<f64>,
    /// Deflection of the launch angle by the finite brake, degrees.
    pub deflection_deg: f64,
    /// Launch angle from the horizontal, degrees.
    pub launch_angle_deg: f64,
    /// Launch speed, m/s.
    pub launch_speed_m_s: f64,
    /// Horizontal distance to the landing, m.
    pub distance_m: f64,
    /// Time of flight, s.
    pub flight_time_s: f64,
}

/// Why a forward prediction is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HopError {
    /// omega_f not positive and finite.
    #[error("flywheel speed must be finite and > 0 rad/s, got {0}")]
    BadOmega(f64),
    /// Negative or non-finite braking time.
    #[error("braking time must be finite and >= 0 s, got {0}")]
    BadBrakeTime(f64),
    /// Non-positive or non-finite torque.
    #[error("braking torque must be finite and > 0 N m, got {0}")]
    BadTorque(f64),
    /// Slope outside (-alpha, 90 - alpha).
    #[error(
        "slope {slope_deg} deg is outside ({min}, {max}) deg, where the robot cannot stand and hop"
    )]
    BadSlope {
        /// The slope given.
        slope_deg: f64,
        /// Lowest slope allowed (-alpha).
        min: f64,
        /// Highest slope allowed (90 - alpha).
        max: f64,
    },
    /// The brake is so slow the launch angle reaches 0 or below: no hop.
    #[error("launch angle {launch_angle_deg:.2} deg <= 0: the brake is too slow for the robot to leave the ground (deflection {deflection_deg:.2} deg)")]
    NoLaunch {
        /// alpha + beta - deflection, degrees.
        launch_angle_deg: f64,
        /// Deflection, degrees.
        deflection_deg: f64,
    },
}

/// Checks a slope lies where hop8 makes sense: 0 < alpha + beta < 90 deg.
pub fn check_slope(params: &Params, slope_deg: f64) -> Result<(), HopError> {
    let a = params.robot.alpha_deg;
    if !(slope_deg.is_finite() && slope_deg > -a && slope_deg < 90.0 - a) {
        return Err(HopError::BadSlope {
            slope_deg,
            min: -a,
            max: 90.0 - a,
        });
    }
    Ok(())
}

/// Predicts the launch and the landing of a hop (hop7, hop9, hop11, hop13).
pub fn forward(
    params: &Params,
    omega_f: f64,
    brake: BrakeSpec,
    slope_deg: f64,
) -> Result<HopPrediction, HopError> {
    if !(omega_f.is_finite() && omega_f > 0.0) {
        return Err(HopError::BadOmega(omega_f));
    }
    check_slope(params, slope_deg)?;
    let r = &params.robot;
    let i_f = r.flywheel_inertia_kg_m2;
    let (dt, torque) = match brake {
        BrakeSpec::Instant => (0.0, None),
        BrakeSpec::Time(dt) => {
            if !(dt.is_finite() && dt >= 0.0) {
                return Err(HopError::BadBrakeTime(dt));
            }
            if dt == 0.0 {
                (0.0, None)
            } else {
                (dt, Some(i_f * omega_f / dt))
            }
        }
        BrakeSpec::Torque(tau) => {
            if !(tau.is_finite() && tau > 0.0) {
                return Err(HopError::BadTorque(tau));
            }
            (i_f * omega_f / tau, Some(tau))
        }
    };
    let eta = r.eta();
    let deflection = match torque {
        // hop13 with hop11 substituted.
        Some(tau) => eta * i_f * omega_f * omega_f / (2.0 * tau),
        None => 0.0,
    };
    let theta = (r.alpha_deg + slope_deg).to_radians() - deflection;
    if theta <= 0.0 {
        return Err(HopError::NoLaunch {
            launch_angle_deg: theta.to_degrees(),
            deflection_deg: deflection.to_degrees(),
        });
    }
    let v = eta * omega_f * r.spike_length_m;
    let g = r.gravity_m_s2;
    Ok(HopPrediction {
        omega_f_rad_s: omega_f,
        slope_deg,
        brake_time_s: dt,
        brake_torque_nm: torque,
        deflection_deg: deflection.to_degrees(),
        launch_angle_deg: theta.to_degrees(),
        launch_speed_m_s: v,
        distance_m: v * v * (2.0 * theta).sin() / g,
        flight_time_s: 2.0 * v * theta.sin() / g,
    })
}

/// Log-spaced values from `lo` to `hi` inclusive (`n` >= 2 points).
pub fn log_space(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let (a, b) = (lo.ln(), hi.ln());
    (0..n)
        .map(|i| (a + (b - a) * i as f64 / (n - 1) as f64).exp())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tau_sweep_45_degree_point() {
        // The paper's braking-torque sweep (section "Braking Torque, Launch Angle and
        // Jump Distance Relationships") reads 45 deg and 102.03 m at omega_f = 366.5
        // rad/s, beta = 15 deg, tau = 0.03 N m. From hop13 and hop9 with
        // model/robot/default.toml: theta_h = 60 deg - eta I_f omega_f^2 / (2 tau) =
        // 45.089 deg and d_h = (eta omega_f l)^2 sin(2 theta_h) / g = 101.60 m (the
        // paper rounds eta).
        let p = Params::default_paper();
        let h = forward(&p, 366.5, BrakeSpec::Torque(0.03), 15.0).unwrap();
        assert!(
            (h.launch_angle_deg - 45.09).abs() < 0.005,
            "{}",
            h.launch_angle_deg
        );
        assert!((h.distance_m - 101.6).abs() < 0.05, "{}", h.distance_m);
    }

    #[test]
    fn time_and_torque_agree_by_hop11() {
        let p = Params::default_paper();
        let a = forward(&p, 300.0, BrakeSpec::Torque(0.05), 10.0).unwrap();
        let b = forward(&p, 300.0, BrakeSpec::Time(a.brake_time_s), 10.0).unwrap();
        assert!((a.distance_m - b.distance_m).abs() < 1e-9 * a.distance_m);
        let expect_dt = p.robot.flywheel_inertia_kg_m2 * 300.0 / 0.05;
        assert!((a.brake_time_s - expect_dt).abs() < 1e-15);
    }

    #[test]
    fn instant_brake_is_hop8_and_hop10() {
        let p = Params::default_paper();
        let r = &p.robot;
        let h = forward(&p, 200.0, BrakeSpec::Instant, -10.0).unwrap();
        assert_eq!(h.launch_angle_deg, 35.0);
        assert_eq!(h.brake_torque_nm, None);
        // hop10 solved for d_h.
        let th = 35f64.to_radians();
        let d = (200.0 * r.eta() * r.spike_length_m).powi(2) * (2.0 * th).sin() / r.gravity_m_s2;
        assert!((h.distance_m - d).abs() < 1e-9 * d);
        assert_eq!(forward(&p, 200.0, BrakeSpec::Time(0.0), -10.0).unwrap(), h);
    }

    #[test]
    fn bad_inputs_are_refused() {
        let p = Params::default_paper();
        assert_eq!(
            forward(&p, -1.0, BrakeSpec::Instant, 0.0),
            Err(HopError::BadOmega(-1.0))
        );
        assert!(matches!(
            forward(&p, 100.0, BrakeSpec::Time(-0.1), 0.0),
            Err(HopError::BadBrakeTime(_))
        ));
        assert!(matches!(
            forward(&p, 100.0, BrakeSpec::Torque(0.0), 0.0),
            Err(HopError::BadTorque(_))
        ));
        assert!(matches!(
            forward(&p, 100.0, BrakeSpec::Instant, -45.0),
            Err(HopError::BadSlope { .. })
        ));
        assert!(matches!(
            forward(&p, 400.0, BrakeSpec::Torque(0.001), 0.0),
            Err(HopError::NoLaunch { .. })
        ));
    }

    #[test]
    fn log_space_ends() {
        let v = log_space(0.01, 10.0, 4);
        assert!((v[0] - 0.01).abs() < 1e-15 && (v[3] - 10.0).abs() < 1e-12);
        assert!((v[1] - 0.1).abs() < 1e-12);
    }
}
