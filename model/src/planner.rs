//! Inverse hop planner: a target distance on a slope gives the flywheel speed and the
//! braking time, checked against what the robot and the bench can do.
//!
//! The paper's planner ([`PlanMode::Paper`]) aims the launch at 45 deg: where
//! alpha + beta > 45 deg it deflects by the excess, dt = 2 (alpha + beta - 45 deg) /
//! (eta omega_f) (hop13 with hop11), otherwise it brakes instantly (dt = 0) and accepts
//! theta_h = alpha + beta; omega_f then follows from hop9 in closed form.
//!
//! A real brake is never instant: the supply's current limit times K bounds the torque,
//! so a stop takes at least dt_min = I_f omega_f / (K I_max) and deflects the launch by at
//! least c omega_f^2, c = eta I_f / (2 K I_max). [`PlanMode::Compensated`] plans with
//! that: deflection max(aim, c omega_f^2), and solves omega_f by bisection (to the last
//! bit) so that the predicted landing is the target.
use serde::{Deserialize, Serialize};

use super::hop::{check_slope, forward, BrakeSpec, HopError, HopPrediction};
use super::params::Params;

/// Which planner. The default, the paper's, is what every command flies unless
/// told otherwise (`brake --plan`, campaigns, traverses and daemon jobs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PlanMode {
    /// The paper's: ideal brake, dt = 0 where no deflection is needed.
    #[default]
    Paper,
    /// Supply-limited brake: the shortest achievable dt, omega_f solved to hit the target.
    Compensated,
}

/// A planned hop. Field names are the JSON keys of `hopbench plan --json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Plan {
    /// Planner used.
    pub mode: PlanMode,
    /// Target horizontal distance, m.
    pub distance_m: f64,
    /// Surface slope, degrees.
    pub slope_deg: f64,
    /// Flywheel speed to reach before braking, rad/s.
    pub omega_f_rad_s: f64,
    /// Braking time, s (0 = instant).
    pub brake_time_s: f64,
    /// Average braking torque, N m (None when instant).
    pub brake_torque_nm: Option<f64>,
    /// Launch angle, degrees.
    pub launch_angle_deg: f64,
    /// Launch speed, m/s.
    pub launch_speed_m_s: f64,
    /// Shortest spin-up that does not tip the robot on the asteroid (hop3), s.
    pub spinup_time_min_s: f64,
    /// Time of flight, s.
    pub flight_time_s: f64,
    /// Things that make the plan doubtful but not refused (too short a brake).
    pub warnings: Vec<String>,
    /// What the simulated closed loop did with this plan, when it was planned with
    /// the loop in it (the bench's compensated planner); `None` otherwise.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub closed_loop: Option<ClosedLoopFigures>,
}

/// The closed loop's part of a plan made by simulating it: the commanded reference
/// (the plan's `omega_f_rad_s` and `brake_time_s`) and what the simulated device did
/// with it, measured as replay measures a recording.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClosedLoopFigures {
    /// The controller simulated (`paper`, `state-feedback`, `integral`, `gains`).
    pub controller_kind: String,
    /// Braking time of the ideal supply-limited plan for the same hop, s.
    pub ideal_brake_time_s: f64,
    /// Flywheel speed of that ideal plan, rad/s.
    pub ideal_omega_f_rad_s: f64,
    /// Simulated speed at brake start, rad/s.
    pub simulated_omega_f_rad_s: f64,
    /// Simulated braking time, s.
    pub simulated_brake_time_s: f64,
    /// Landing of the simulated brake (closed-form model), m.
    pub simulated_distance_m: f64,
    /// Whether the simulated spin-up reported Settled before its brake.
    pub settled: bool,
}

/// Why a plan is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// Distance not positive.
    #[error("distance must be finite and > 0 m, got {0}")]
    BadDistance(f64),
    /// Slope out of range, or another forward-model refusal.
    #[error(transparent)]
    Hop(#[from] HopError),
    /// The launch would leave the asteroid.
    #[error("launch speed {speed_m_s:.5} m/s for {distance_m} m is at or above the escape speed {escape_m_s} m/s: the robot would leave the asteroid")]
    EscapeSpeed {
        /// Target, m.
        distance_m: f64,
        /// Required launch speed, m/s.
        speed_m_s: f64,
        /// Escape speed, m/s.
        escape_m_s: f64,
    },
    /// The motor cannot spin that fast on the supply.
    #[error("omega_f {omega_rad_s:.2} rad/s is above what the motor reaches at {supply_v} V ({max_rad_s:.2} rad/s = K V / (K^2 + R b))")]
    MotorReach {
        /// Required speed, rad/s.
        omega_rad_s: f64,
        /// Motor's steady-state speed at the supply voltage, rad/s.
        max_rad_s: f64,
        /// Supply voltage, V.
        supply_v: f64,
    },
    /// With the supply-limited brake, no flywheel speed reaches that far.
    #[error("{distance_m} m on {slope_deg} deg is beyond what a supply-limited brake reaches: at most {max_distance_m:.3} m (omega_f {omega_rad_s:.2} rad/s, brake {brake_torque_nm:.4} N m)")]
    BeyondBrakeReach {
        /// Target, m.
        distance_m: f64,
        /// Slope, degrees.
        slope_deg: f64,
        /// Longest hop possible, m.
        max_distance_m: f64,
        /// Flywheel speed of that hop, rad/s.
        omega_rad_s: f64,
        /// Largest braking torque, N m.
        brake_torque_nm: f64,
    },
    /// Bad traverse settings.
    #[error("traverse: {0}")]
    BadTraverse(String),
}

/// Shortest braking time the supply allows from `omega_f`: I_f omega_f / (K I_max), s.
pub fn min_brake_time(params: &Params, omega_f: f64) -> f64 {
    params.robot.flywheel_inertia_kg_m2 * omega_f / params.max_brake_torque_nm()
}

/// Shortest spin-up that keeps the motor torque under tau_min = m_p g l sin(alpha + beta)
/// (hop3): T_min = I_f omega_f / tau_min, s.
pub fn spinup_time_min(params: &Params, omega_f: f64, slope_deg: f64) -> f64 {
    let r = &params.robot;
    let tau_min = r.platform_mass_kg
        * r.gravity_m_s2
        * r.spike_length_m
        * (r.alpha_deg + slope_deg).to_radians().sin();
    r.flywheel_inertia_kg_m2 * omega_f / tau_min
}

/// Distance model of the compensated planner as a function of u = omega_f^2.
struct Reach {
    /// Undeflected angle alpha + beta, rad.
    theta0: f64,
    /// Deflection aimed at, rad (to bring the launch down to 45 deg).
    aim: f64,
    /// Deflection per omega^2 of the fastest brake, rad s^2.
    c: f64,
    /// Distance per omega^2 at sin(2 theta) = 1, m s^2.
    k: f64,
}

impl Reach {
    fn new(params: &Params, slope_deg: f64) -> Reach {
        let r = &params.robot;
        let theta0 = (r.alpha_deg + slope_deg).to_radians();
        let eta = r.eta();
        Reach {
            theta0,
            aim: (theta0 - std::f64::consts::FRAC_PI_4).max(0.0),
            c: eta * r.flywheel_inertia_kg_m2 / (2.0 * params.max_brake_torque_nm()),
            k: (eta * r.spike_length_m).powi(2) / r.gravity_m_s2,
        }
    }
    fn theta(&self, u: f64) -> f64 {
        self.theta0 - self.aim.max(self.c * u)
    }
    fn distance(&self, u: f64) -> f64 {
        self.k * u * (2.0 * self.theta(u)).sin()
    }
    /// d/du of distance / k where the deflection is c u.
    fn slope_sign(&self, u: f64) -> f64 {
        let th = self.theta(u);
        (2.0 * th).sin() - 2.0 * self.c * u * (2.0 * th).cos()
    }
}

/// Bisection of a sign change of `f` on [lo, hi] (f(lo) > 0 >= f(hi)) to the last bit.
fn bisect(mut lo: f64, mut hi: f64, f: impl Fn(f64) -> f64) -> f64 {
    for _ in 0..2000 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if f(mid) > 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Plans one hop of `distance_m` on `slope_deg`, refusing what cannot be done.
pub fn plan(
    params: &Params,
    distance_m: f64,
    slope_deg: f64,
    mode: PlanMode,
) -> Result<Plan, PlanError> {
    if !(distance_m.is_finite() && distance_m > 0.0) {
        return Err(PlanError::BadDistance(distance_m));
    }
    check_slope(params, slope_deg)?;
    let r = &params.robot;
    let eta = r.eta();
    let reach = Reach::new(params, slope_deg);
    let (omega, brake) = match mode {
        PlanMode::Paper => {
            let theta = reach.theta0 - reach.aim;
            let omega = (distance_m / (reach.k * (2.0 * theta).sin())).sqrt();
            let brake = if reach.aim > 0.0 {
                BrakeSpec::Time(2.0 * reach.aim / (eta * omega))
            } else {
                BrakeSpec::Instant
            };
            (omega, brake)
        }
        PlanMode::Compensated => {
            let u_lo = reach.aim / reach.c;
            let u_zero = reach.theta0 / reach.c;
            let u_peak = bisect(u_lo, u_zero, |u| reach.slope_sign(u));
            let d_peak = reach.distance(u_peak);
            if distance_m > d_peak {
                return Err(PlanError::BeyondBrakeReach {
                    distance_m,
                    slope_deg,
                    max_distance_m: d_peak,
                    omega_rad_s: u_peak.sqrt(),
                    brake_torque_nm: params.max_brake_torque_nm(),
                });
            }
            let u = if reach.distance(u_lo) >= distance_m {
                // The aimed 45 deg deflection is slower than the fastest brake: exact.
                distance_m / reach.k
            } else {
                bisect(u_lo, u_peak, |u| distance_m - reach.distance(u))
            };
            let omega = u.sqrt();
            let dt = 2.0 * reach.aim.max(reach.c * u) / (eta * omega);
            (omega, BrakeSpec::Time(dt))
        }
    };
    let hop = forward(params, omega, brake, slope_deg)?;
    if hop.launch_speed_m_s >= r.escape_speed_m_s {
        return Err(PlanError::EscapeSpeed {
            distance_m,
            speed_m_s: hop.launch_speed_m_s,
            escape_m_s: r.escape_speed_m_s,
        });
    }
    let max_w = params.max_motor_speed_rad_s();
    if omega > max_w {
        return Err(PlanError::MotorReach {
            omega_rad_s: omega,
            max_rad_s: max_w,
            supply_v: params.bench.supply_voltage_v,
        });
    }
    let mut warnings = Vec::new();
    let dt_min = min_brake_time(params, omega);
    // Relative slack: the compensated plan sits exactly on the limit.
    if hop.brake_time_s < dt_min * (1.0 - 1e-12) {
        warnings.push(short_brake_warning(params, &hop, dt_min));
    }
    Ok(Plan {
        mode,
        distance_m,
        slope_deg,
        omega_f_rad_s: omega,
        brake_time_s: hop.brake_time_s,
        brake_torque_nm: hop.brake_torque_nm,
        launch_angle_deg: hop.launch_angle_deg,
        launch_speed_m_s: hop.launch_speed_m_s,
        spinup_time_min_s: spinup_time_min(params, omega, slope_deg),
        flight_time_s: hop.flight_time_s,
        warnings,
        closed_loop: None,
    })
}

fn short_brake_warning(params: &Params, hop: &HopPrediction, dt_min: f64) -> String {
    let asked = if hop.brake_time_s == 0.0 {
        "an instant brake".to_string()
    } else {
        format!("brake time {:.4} s", hop.brake_time_s)
    };
    let head = format!(
        "{asked} is shorter than the supply can brake ({} A x K = {:.4} N m): the shortest is {:.4} s",
        params.bench.supply_current_limit_a,
        params.max_brake_torque_nm(),
        dt_min
    );
    match forward(params, hop.omega_f_rad_s, BrakeSpec::Time(dt_min), hop.slope_deg) {
        Ok(real) => format!(
            "{head}, which gives a launch angle of {:.2} deg and {:.2} m ({:+.1} %); --compensate plans for it",
            real.launch_angle_deg,
            real.distance_m,
            (real.distance_m / hop.distance_m - 1.0) * 100.0
        ),
        Err(e) => format!("{head}, with which the robot does not hop: {e}"),
    }
}

/// The planner's row for each distance (the paper's table layout), in order.
pub fn plan_table(
    params: &Params,
    slope_deg: f64,
    distances_m: &[f64],
    mode: PlanMode,
) -> Vec<Result<Plan, PlanError>> {
    distances_m
        .iter()
        .map(|&d| plan(params, d, slope_deg, mode))
        .collect()
}

/// The paper's table distances, m.
pub const TABLE_DISTANCES_M: [f64; 6] = [5.0, 10.0, 30.0, 50.0, 70.0, 100.0];

/// One hop of a traverse.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TraverseHop {
    /// Position the hop starts from, m along the traverse.
    pub from_m: f64,
    /// Position it is planned to land on, m.
    pub to_m: f64,
    /// True when the hop goes back (after overshooting); the slope is then reversed.
    pub backwards: bool,
    /// The hop's plan (distance and slope as seen in the hop's direction).
    pub plan: Plan,
}

/// A long distance split into hops.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TraversePlan {
    /// Goal, m along the traverse from its origin.
    pub target_m: f64,
    /// Where this plan starts, m.
    pub start_m: f64,
    /// Slope of the ground in the forward direction, degrees.
    pub slope_deg: f64,
    /// A landing within this of the goal is done, m.
    pub tolerance_m: f64,
    /// Longest single hop, m.
    pub max_hop_m: f64,
    /// Planner used for each hop.
    pub mode: PlanMode,
    /// The hops, in order (empty when the start is within tolerance).
    pub hops: Vec<TraverseHop>,
}

/// Splits `target_m` on `slope_deg` into hops of at most `max_hop_m`, the last one
/// shorter, stopping once within `tolerance_m` (the paper: 385 m = 3 x 100 + 85).
pub fn plan_traverse(
    params: &Params,
    target_m: f64,
    slope_deg: f64,
    max_hop_m: f64,
    tolerance_m: f64,
    mode: PlanMode,
) -> Result<TraversePlan, PlanError> {
    traverse_from(
        params,
        0.0,
        target_m,
        slope_deg,
        max_hop_m,
        tolerance_m,
        mode,
    )
}

/// Replans the rest of `traverse` from where the last hop actually landed
/// (`landed_at_m`, measured from the traverse's origin); overshoots hop back.
pub fn replan_from(
    params: &Params,
    traverse: &TraversePlan,
    landed_at_m: f64,
) -> Result<TraversePlan, PlanError> {
    if !landed_at_m.is_finite() {
        return Err(PlanError::BadTraverse(format!(
            "landing position must be finite, got {landed_at_m}"
        )));
    }
    traverse_from(
        params,
        landed_at_m,
        traverse.target_m,
        traverse.slope_deg,
        traverse.max_hop_m,
        traverse.tolerance_m,
        traverse.mode,
    )
}

/// Most hops one traverse plan may hold: a plan is refused above it, counted before
/// any hop is planned, so that no distance or hop length can make the planner (or a
/// traverse flown from it) allocate without bound. 385 m in hops of 100 m needs 4.
pub const MAX_TRAVERSE_HOPS: usize = 1000;

/// Hops a traverse of `left_m` needs in hops of at most `max_hop_m` to come within
/// `tolerance_m` (counted, not planned; can be far above any `usize`).
pub fn traverse_hops_needed(left_m: f64, max_hop_m: f64, tolerance_m: f64) -> f64 {
    if left_m <= tolerance_m {
        0.0
    } else {
        ((left_m - tolerance_m) / max_hop_m).ceil()
    }
}

fn too_many_hops(left_m: f64, max_hop_m: f64, needed: f64) -> PlanError {
    PlanError::BadTraverse(format!(
        "{left_m} m in hops of at most {max_hop_m} m needs {needed:.0} hops, more than the \
         {MAX_TRAVERSE_HOPS} a traverse may plan; give a longer max hop or a shorter distance"
    ))
}

fn traverse_from(
    params: &Params,
    start_m: f64,
    target_m: f64,
    slope_deg: f64,
    max_hop_m: f64,
    tolerance_m: f64,
    mode: PlanMode,
) -> Result<TraversePlan, PlanError> {
    if !(target_m.is_finite() && target_m > 0.0) {
        return Err(PlanError::BadTraverse(format!(
            "distance must be finite and > 0 m, got {target_m}"
        )));
    }
    if !(max_hop_m.is_finite() && max_hop_m > 0.0) {
        return Err(PlanError::BadTraverse(format!(
            "max hop must be finite and > 0 m, got {max_hop_m}"
        )));
    }
    if !(tolerance_m.is_finite() && tolerance_m >= 0.0 && tolerance_m < max_hop_m) {
        return Err(PlanError::BadTraverse(format!(
            "tolerance must be >= 0 m and below the max hop {max_hop_m} m, got {tolerance_m}"
        )));
    }
    let backwards = start_m > target_m;
    let sign = if backwards { -1.0 } else { 1.0 };
    let hop_slope = sign * slope_deg;
    let mut left = (target_m - start_m).abs();
    let needed = traverse_hops_needed(left, max_hop_m, tolerance_m);
    if needed > MAX_TRAVERSE_HOPS as f64 {
        return Err(too_many_hops(left, max_hop_m, needed));
    }
    let mut at = start_m;
    let mut hops = Vec::new();
    while left > tolerance_m {
        if hops.len() >= MAX_TRAVERSE_HOPS {
            // Rounding put the count one over the estimate's limit.
            return Err(too_many_hops(left, max_hop_m, needed));
        }
        let d = left.min(max_hop_m);
        let plan = plan(params, d, hop_slope, mode)?;
        hops.push(TraverseHop {
            from_m: at,
            to_m: at + sign * d,
            backwards,
            plan,
        });
        at += sign * d;
        left -= d;
    }
    Ok(TraversePlan {
        target_m,
        start_m,
        slope_deg,
        tolerance_m,
        max_hop_m,
        mode,
        hops,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> Params {
        Params::default_paper()
    }

    /// The paper's beta = 20 deg table (tab5to100-1), kept verbatim in
    /// `tests/fixtures/paper-table-beta20.tex`.
    fn paper_table() -> Option<Vec<(String, Vec<f64>)>> {
        let tex = include_str!("../tests/fixtures/paper-table-beta20.tex");
        let end = tex.find("\\label{tab5to100-1}")?;
        let start = tex[..end].rfind("\\begin{tabular}")?;
        let rows = tex[start..end]
            .lines()
            .filter_map(|l| {
                let cells: Vec<&str> = l.split('&').map(str::trim).collect();
                let nums: Vec<f64> = cells[2.min(cells.len())..]
                    .iter()
                    .filter_map(|c| c.trim_end_matches("\\\\").trim().parse().ok())
                    .collect();
                (nums.len() == 6).then(|| (cells[1].to_string(), nums))
            })
            .collect();
        Some(rows)
    }

    #[test]
    fn beta_20_table_within_half_percent() {
        let rows = paper_table().expect("table tab5to100-1 in the paper");
        assert_eq!(rows.len(), 6, "{rows:?}");
        let get = |key: &str| {
            rows.iter()
                .find(|(k, _)| k.contains(key))
                .map(|(_, v)| v.clone())
                .unwrap()
        };
        let (w, t, ls) = (get("omega_f"), get("T_{min}"), get("L_s"));
        for (i, d) in TABLE_DISTANCES_M.iter().enumerate() {
            let pl = plan(&p(), *d, 20.0, PlanMode::Paper).unwrap();
            // Within 0.5 %, or equal once rounded as printed (L_s is printed to 0.1 cm/s,
            // so 2.0 stands for anything in [1.95, 2.05)).
            let close = |got: f64, want: f64| ((got - want) / want).abs() < 0.005;
            let close_ls =
                |got: f64, want: f64| close(got, want) || (got * 10.0).round() == want * 10.0;
            assert!(
                close(pl.omega_f_rad_s, w[i]),
                "{d} m omega {} vs {}",
                pl.omega_f_rad_s,
                w[i]
            );
            assert!(
                close(pl.spinup_time_min_s, t[i]),
                "{d} m T_min {} vs {}",
                pl.spinup_time_min_s,
                t[i]
            );
            assert!(
                close_ls(pl.launch_speed_m_s * 100.0, ls[i]),
                "{d} m L_s {} vs {}",
                pl.launch_speed_m_s,
                ls[i]
            );
        }
    }

    #[test]
    fn exact_dt_not_the_printed_rounding() {
        // The paper's table "Surface slope beta = 20 deg" (section "Deflecting the
        // Launch Angle") prints dt 2.78 s at 5 m and 0.56 s at 100 m. The closed form
        // gives: theta_h = 45 deg, so v_h = sqrt(d g) (hop9), omega_f = v_h / (eta l)
        // (hop7) and dt = 2 beta / (eta omega_f) (hop13 with hop11); with
        // model/robot/default.toml (eta = 3.399e-3) that is 2.526 s and 0.5649 s.
        let a = plan(&p(), 5.0, 20.0, PlanMode::Paper).unwrap();
        let b = plan(&p(), 100.0, 20.0, PlanMode::Paper).unwrap();
        assert!((a.brake_time_s - 2.5262).abs() < 1e-4, "{}", a.brake_time_s);
        assert!(
            (b.brake_time_s - 0.56487).abs() < 1e-5,
            "{}",
            b.brake_time_s
        );
        assert!((a.launch_angle_deg - 45.0).abs() < 1e-9);
    }

    #[test]
    fn forward_of_inverse_is_the_target() {
        let params = p();
        for mode in [PlanMode::Paper, PlanMode::Compensated] {
            for slope in (-30..=30).step_by(5) {
                for d in [1.0, 2.5, 5.0, 10.0, 30.0, 50.0, 70.0, 85.0, 100.0, 110.0] {
                    let pl = match plan(&params, d, slope as f64, mode) {
                        Ok(pl) => pl,
                        // Only the physical limits may refuse (checked elsewhere).
                        Err(
                            PlanError::EscapeSpeed { .. }
                            | PlanError::MotorReach { .. }
                            | PlanError::BeyondBrakeReach { .. },
                        ) => continue,
                        Err(e) => panic!("{mode:?} {slope} {d}: {e}"),
                    };
                    let h = forward(
                        &params,
                        pl.omega_f_rad_s,
                        BrakeSpec::Time(pl.brake_time_s),
                        slope as f64,
                    )
                    .unwrap();
                    assert!(
                        ((h.distance_m - d) / d).abs() < 1e-9,
                        "{mode:?} {slope} deg {d} m -> {}",
                        h.distance_m
                    );
                    assert!((h.launch_angle_deg - pl.launch_angle_deg).abs() < 1e-9);
                }
            }
        }
    }

    #[test]
    fn grid_is_mostly_feasible() {
        // The refusal branch above must not swallow the grid.
        let n = (-30..=30)
            .step_by(5)
            .filter(|s| plan(&p(), 100.0, *s as f64, PlanMode::Paper).is_ok())
            .count();
        assert!(n >= 10, "{n}");
    }

    #[test]
    fn paper_plan_100m_on_minus_15_lands_short_with_a_real_brake() {
        let params = p();
        let pl = plan(&params, 100.0, -15.0, PlanMode::Paper).unwrap();
        assert_eq!(pl.brake_time_s, 0.0);
        assert_eq!(pl.brake_torque_nm, None);
        assert!(
            (pl.omega_f_rad_s - 390.713).abs() < 1e-3,
            "{}",
            pl.omega_f_rad_s
        );
        // Expected figures, from model/robot/default.toml: the paper's plan brakes
        // instantly, theta_h = 45 - 15 = 30 deg, so v_h = sqrt(100 g / sin 60 deg)
        // (hop9) and omega_f = v_h / (eta l) = 390.71 rad/s (hop7). The supply brakes
        // it in dt = I_f omega_f / (K I_max) = 3.42e-5 * 390.71 / (47.96e-3 * 2.0) =
        // 0.13931 s, which deflects the launch by eta omega_f dt / 2 = 5.300 deg (hop13
        // with hop11): theta_h = 24.70 deg, and the hop lands
        // 1 - sin(49.40 deg) / sin(60 deg) = 12.33 % short.
        let dt = min_brake_time(&params, pl.omega_f_rad_s);
        assert!((dt - 0.13931).abs() < 1e-5, "{dt}");
        let real = forward(&params, pl.omega_f_rad_s, BrakeSpec::Time(dt), -15.0).unwrap();
        let short = 1.0 - real.distance_m / 100.0;
        assert!((short - 0.12327).abs() < 1e-4, "{short}");
        assert!(
            (real.deflection_deg - 5.3002).abs() < 1e-3,
            "{}",
            real.deflection_deg
        );
        assert_eq!(pl.warnings.len(), 1);
        let w = &pl.warnings[0];
        assert!(w.contains(&format!("{dt:.4} s")), "{w}");
        assert!(w.contains(&format!("{:.2} m", real.distance_m)), "{w}");
        assert!(
            w.contains(&format!("{:.2} deg", real.launch_angle_deg)),
            "{w}"
        );
    }

    #[test]
    fn compensated_hits_the_target_with_the_supply_limited_brake() {
        let params = p();
        let pl = plan(&params, 100.0, -15.0, PlanMode::Compensated).unwrap();
        assert!(pl.warnings.is_empty(), "{:?}", pl.warnings);
        let dt_min = min_brake_time(&params, pl.omega_f_rad_s);
        assert!(((pl.brake_time_s - dt_min) / dt_min).abs() < 1e-12);
        let h = forward(&params, pl.omega_f_rad_s, BrakeSpec::Time(dt_min), -15.0).unwrap();
        assert!(
            ((h.distance_m - 100.0) / 100.0).abs() < 1e-9,
            "{}",
            h.distance_m
        );
        let paper = plan(&params, 100.0, -15.0, PlanMode::Paper).unwrap();
        assert!(pl.omega_f_rad_s > paper.omega_f_rad_s);
    }

    #[test]
    fn compensated_equals_paper_where_the_aimed_brake_is_slow_enough() {
        let a = plan(&p(), 50.0, 20.0, PlanMode::Paper).unwrap();
        let b = plan(&p(), 50.0, 20.0, PlanMode::Compensated).unwrap();
        assert!((a.omega_f_rad_s - b.omega_f_rad_s).abs() < 1e-9);
        assert!((a.brake_time_s - b.brake_time_s).abs() < 1e-9);
    }

    #[test]
    fn refusals() {
        let params = p();
        assert!(matches!(
            plan(&params, 200.0, 0.0, PlanMode::Paper),
            Err(PlanError::EscapeSpeed { .. })
        ));
        assert!(matches!(
            plan(&params, 0.0, 0.0, PlanMode::Paper),
            Err(PlanError::BadDistance(_))
        ));
        assert!(matches!(
            plan(&params, 10.0, 50.0, PlanMode::Paper),
            Err(PlanError::Hop(_))
        ));
        // A weaker supply voltage: 100 m needs more speed than the motor reaches.
        let mut weak = params.clone();
        weak.bench.supply_voltage_v = 12.0;
        let err = plan(&weak, 100.0, 0.0, PlanMode::Paper).unwrap_err();
        assert!(matches!(err, PlanError::MotorReach { .. }), "{err}");
        // A tiny supply current: the brake deflects so much nothing reaches 50 m.
        let mut soft = params.clone();
        soft.bench.supply_current_limit_a = 0.2;
        let err = plan(&soft, 50.0, -20.0, PlanMode::Compensated).unwrap_err();
        assert!(matches!(err, PlanError::BeyondBrakeReach { .. }), "{err}");
    }

    #[test]
    fn traverse_385_is_three_hundreds_and_85() {
        let t = plan_traverse(&p(), 385.0, 0.0, 100.0, 5.0, PlanMode::Paper).unwrap();
        let d: Vec<f64> = t.hops.iter().map(|h| h.plan.distance_m).collect();
        assert_eq!(d, vec![100.0, 100.0, 100.0, 85.0]);
        assert_eq!(t.hops[3].to_m, 385.0);
    }

    #[test]
    fn replan_from_a_short_and_a_long_landing() {
        let params = p();
        let t = plan_traverse(&params, 385.0, 10.0, 100.0, 5.0, PlanMode::Compensated).unwrap();
        let r = replan_from(&params, &t, 91.0).unwrap();
        let d: Vec<f64> = r.hops.iter().map(|h| h.plan.distance_m).collect();
        assert_eq!(d, vec![100.0, 100.0, 94.0]);
        let back = replan_from(&params, &t, 395.0).unwrap();
        assert_eq!(back.hops.len(), 1);
        assert!(back.hops[0].backwards);
        assert_eq!(back.hops[0].plan.slope_deg, -10.0);
        assert_eq!(back.hops[0].to_m, 385.0);
        assert!(replan_from(&params, &t, 382.0).unwrap().hops.is_empty());
        assert!(replan_from(&params, &t, f64::NAN).is_err());
        assert!(plan_traverse(&params, 385.0, 0.0, 100.0, 100.0, PlanMode::Paper).is_err());
    }

    #[test]
    fn traverses_needing_too_many_hops_are_refused_before_planning() {
        let params = p();
        for (distance, max_hop) in [(1e12, 100.0), (385.0, 1e-9), (f64::MAX, 100.0)] {
            let e = plan_traverse(&params, distance, 0.0, max_hop, 0.0, PlanMode::Paper)
                .unwrap_err()
                .to_string();
            assert!(e.contains("more than the 1000"), "{e}");
        }
        // At the limit the plan is made: 1000 hops of 10 m.
        let t = plan_traverse(&params, 10_000.0, 0.0, 10.0, 0.0, PlanMode::Paper).unwrap();
        assert_eq!(t.hops.len(), MAX_TRAVERSE_HOPS);
        assert!(plan_traverse(&params, 10_010.0, 0.0, 10.0, 0.0, PlanMode::Paper).is_err());
        assert_eq!(traverse_hops_needed(385.0, 100.0, 5.0), 4.0);
        assert_eq!(traverse_hops_needed(4.0, 100.0, 5.0), 0.0);
    }
}
