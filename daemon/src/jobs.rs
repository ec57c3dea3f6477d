//! The checks every job passes before it is queued and again before it runs, so a
//! bad request is refused at once with its reason (and, for a campaign file, its
//! line) rather than failing later, and a job that no longer passes (a queue file
//! from an earlier version, a robot file changed since) fails with the reason
//! instead of running.
//!
//! [`check`] is the one function for both places: [`crate::state::Shared`] calls it
//! at submission, the executor ([`crate::exec`]) calls it to get what it flies, and
//! the daemon's start-up calls it on every unfinished job of the stored queue. It
//! plans the job with the planner the run uses (the campaign's plan, the brake's
//! plan, the traverse's hops, with their caps on experiments and hops counted before
//! anything is planned) and checks every experiment against the device's limits
//! with the rules the firmware applies ([`check_device_limits`]), when the device's
//! limits are known (from its last handshake).

use std::path::Path;

use hopbench_bench::campaign::file::{DEFAULT_SPIN_UP, MAX_SLOPE_DEG};
use hopbench_bench::campaign::plan::campaign_params;
use hopbench_bench::campaign::runner::Prepared;
use hopbench_bench::campaign::{Campaign, ResolvedPlan};
use hopbench_bench::experiment::{check_device_limits, BrakeMode, ExperimentSpec};
use hopbench_model::experiment::{spec_for_plan, ControllerSpec};
use hopbench_model::params::Params;
use hopbench_model::planner::{plan, plan_traverse, PlanError, PlanMode, TraversePlan};
use hopbench_protocol::Limits;

use super::api::JobSpec;

/// Longest hop of a traverse that names none, m (as `hopbench traverse`).
pub const TRAVERSE_MAX_HOP_M: f64 = 100.0;

/// What a job's checks made of it: what the executor flies.
#[derive(Debug, Clone)]
pub enum Checked {
    /// A campaign, parsed and planned.
    Campaign(Box<Prepared>),
    /// One experiment (its id is the executor's to set).
    Brake {
        /// What to fly.
        spec: Box<ExperimentSpec>,
        /// The controller to configure (the job's kind, state feedback by default).
        controller: ControllerSpec,
    },
    /// A traverse's parameters, with its initial plan.
    Traverse {
        /// Longest hop, m (the job's or [`TRAVERSE_MAX_HOP_M`]).
        max_hop_m: f64,
        /// The plan before the first hop.
        plan: Box<TraversePlan>,
        /// The controller every hop configures.
        controller: ControllerSpec,
    },
}

fn positive(name: &str, v: f64) -> Result<(), String> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(format!("{name} must be a finite number above 0, not {v}"))
    }
}

fn slope(v: f64) -> Result<(), String> {
    if v.is_finite() && v.abs() <= MAX_SLOPE_DEG {
        Ok(())
    } else {
        Err(format!(
            "slope {v} deg is out of the range -{MAX_SLOPE_DEG}..{MAX_SLOPE_DEG} deg"
        ))
    }
}

/// The controller a brake or traverse job names (`None`: the default state feedback);
/// an unknown kind is refused naming it and the kinds there are.
fn controller_of(kind: &Option<String>) -> Result<ControllerSpec, String> {
    match kind {
        None => Ok(ControllerSpec::DEFAULT),
        Some(k) => ControllerSpec::from_kind_name(k).map_err(|e| format!("controller: {e}")),
    }
}

/// The spec's own checks and, when known, the device's limits.
fn fits(spec: &ExperimentSpec, limits: Option<&Limits>) -> Result<(), String> {
    spec.validate().map_err(|e| e.to_string())?;
    match limits {
        Some(l) => check_device_limits(spec, l).map_err(|e| e.to_string()),
        None => Ok(()),
    }
}

/// Checks a job with the daemon's robot file (`robot`; a campaign may name its own)
/// and the device's `limits` when they are known; the error says what is wrong.
pub fn check(
    spec: &JobSpec,
    robot: Option<&Path>,
    limits: Option<&Limits>,
) -> Result<Checked, String> {
    match spec {
        JobSpec::Campaign { path, toml } => {
            let prepared = prepare(path, toml, robot)?;
            let c = &prepared.campaign;
            for e in &prepared.plan.experiments {
                let s = spec_for_plan(&e.id, &e.plan, &c.spin_up, c.decimation as u16);
                fits(&s, limits).map_err(|why| format!("experiment {}: {why}", e.id))?;
            }
            Ok(Checked::Campaign(Box::new(prepared)))
        }
        JobSpec::Brake {
            omega_rad_s,
            brake_time_s,
            slope_deg,
            distance_m,
            controller,
        } => {
            let controller = controller_of(controller)?;
            let params = Params::load_or_default(robot).map_err(|e| e.to_string())?;
            let spec = match (omega_rad_s, brake_time_s, slope_deg, distance_m) {
                (Some(w), Some(t), None, None) => {
                    positive("omega_rad_s", *w)?;
                    positive("brake_time_s", *t)?;
                    // The planner's limit on a speed it would plan.
                    let max_w = params.max_motor_speed_rad_s();
                    if *w > max_w {
                        return Err(PlanError::MotorReach {
                            omega_rad_s: *w,
                            max_rad_s: max_w,
                            supply_v: params.bench.supply_voltage_v,
                        }
                        .to_string());
                    }
                    ExperimentSpec::new("job", *w, BrakeMode::for_time(*t))
                }
                (None, None, Some(s), Some(d)) => {
                    slope(*s)?;
                    positive("distance_m", *d)?;
                    let p =
                        plan(&params, *d, *s, PlanMode::default()).map_err(|e| e.to_string())?;
                    spec_for_plan("job", &p, &DEFAULT_SPIN_UP, 1)
                }
                _ => {
                    return Err("a brake needs either omega_rad_s and brake_time_s, or \
                                slope_deg and distance_m to plan them"
                        .into())
                }
            };
            fits(&spec, limits)?;
            Ok(Checked::Brake {
                spec: Box::new(spec),
                controller,
            })
        }
        JobSpec::Traverse {
            distance_m,
            tolerance_m,
            slope_deg,
            max_hop_m,
            controller,
        } => {
            let controller = controller_of(controller)?;
            positive("distance_m", *distance_m)?;
            positive("tolerance_m", *tolerance_m)?;
            slope(*slope_deg)?;
            if let Some(m) = max_hop_m {
                positive("max_hop_m", *m)?;
            }
            let max_hop_m = max_hop_m.unwrap_or(TRAVERSE_MAX_HOP_M);
            let params = Params::load_or_default(robot).map_err(|e| e.to_string())?;
            let plan = plan_traverse(
                &params,
                *distance_m,
                *slope_deg,
                max_hop_m,
                *tolerance_m,
                PlanMode::Paper,
            )
            .map_err(|e| e.to_string())?;
            for (i, h) in plan.hops.iter().enumerate() {
                let s = spec_for_plan(&format!("hop{:02}", i + 1), &h.plan, &DEFAULT_SPIN_UP, 1);
                fits(&s, limits).map_err(|why| format!("hop {}: {why}", i + 1))?;
            }
            Ok(Checked::Traverse {
                max_hop_m,
                plan: Box::new(plan),
                controller,
            })
        }
    }
}

/// A campaign sent inline: parsed (a relative robot path resolved against the
/// file's folder, as `hopbench campaign` does), its robot loaded and planned.
fn prepare(path: &Path, toml: &str, robot: Option<&Path>) -> Result<Prepared, String> {
    if !path.is_absolute() {
        return Err(format!(
            "campaign path {} must be absolute (robot files resolve against it)",
            path.display()
        ));
    }
    let mut campaign = Campaign::parse(toml, path).map_err(|e| e.to_string())?;
    if let Some(r) = campaign.robot.as_mut().filter(|r| r.is_relative()) {
        *r = path.parent().map_or_else(|| r.clone(), |dir| dir.join(&*r));
    }
    let params = campaign_params(&campaign, robot).map_err(|e| e.to_string())?;
    let plan = ResolvedPlan::resolve(&campaign, &params).map_err(|e| e.to_string())?;
    Ok(Prepared {
        text: toml.to_string(),
        campaign,
        params,
        plan,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brake(w: Option<f64>, t: Option<f64>) -> JobSpec {
        JobSpec::Brake {
            omega_rad_s: w,
            brake_time_s: t,
            slope_deg: None,
            distance_m: None,
            controller: None,
        }
    }

    fn traverse(distance_m: f64, max_hop_m: Option<f64>) -> JobSpec {
        JobSpec::Traverse {
            distance_m,
            tolerance_m: 5.0,
            slope_deg: 0.0,
            max_hop_m,
            controller: None,
        }
    }

    fn refused(spec: &JobSpec, limits: Option<&Limits>) -> String {
        match check(spec, None, limits) {
            Err(e) => e,
            Ok(c) => panic!("accepted: {c:?}"),
        }
    }

    #[test]
    fn brakes_need_a_full_pair_of_parameters() {
        let Checked::Brake { spec, controller } =
            check(&brake(Some(300.0), Some(0.2)), None, None).unwrap()
        else {
            panic!("not a brake")
        };
        assert_eq!(spec.omega_rad_s, 300.0);
        assert_eq!(controller, ControllerSpec::DEFAULT);
        assert!(refused(&brake(Some(300.0), None), None).contains("brake_time_s"));
        assert!(refused(&brake(Some(-1.0), Some(0.2)), None).contains("omega_rad_s"));
    }

    #[test]
    fn brakes_beyond_the_motor_or_the_device_are_refused_before_queueing() {
        // The planner's motor reach, known without a device.
        let e = refused(&brake(Some(1e9), Some(0.2)), None);
        assert!(e.contains("above what the motor reaches"), "{e}");
        // A brake time the wire cannot carry: the experiment's own check.
        let e = refused(&brake(Some(300.0), Some(1e9)), None);
        assert!(e.contains("brake time"), "{e}");
        // The device's limits, when known, with the firmware's rule: a device whose
        // maximum speed is 200 rad/s refuses a target of 300.
        let mut limits = Limits {
            supply_voltage_v: 24.0,
            supply_current_a: 2.0,
            max_speed_rad_s: 1000.0,
            max_current_a: 5.0,
        };
        check(&brake(Some(300.0), Some(0.2)), None, Some(&limits)).unwrap();
        limits.max_speed_rad_s = 200.0;
        let e = refused(&brake(Some(300.0), Some(0.2)), Some(&limits));
        assert!(e.contains("refuse spin_up (out_of_limits)"), "{e}");
        // Planned brakes and traverse hops meet the same limits.
        let planned = JobSpec::Brake {
            omega_rad_s: None,
            brake_time_s: None,
            slope_deg: Some(0.0),
            distance_m: Some(100.0),
            controller: None,
        };
        assert!(refused(&planned, Some(&limits)).contains("out_of_limits"));
        let e = refused(&traverse(385.0, None), Some(&limits));
        assert!(e.starts_with("hop 1: "), "{e}");
    }

    #[test]
    fn traverses_are_planned_with_their_hop_cap_at_submission() {
        let Checked::Traverse {
            plan, max_hop_m, ..
        } = check(&traverse(385.0, None), None, None).unwrap()
        else {
            panic!("not a traverse")
        };
        assert_eq!((plan.hops.len(), max_hop_m), (4, TRAVERSE_MAX_HOP_M));
        let e = refused(&traverse(1e12, None), None);
        assert!(e.contains("more than the 1000"), "{e}");
        let e = refused(&traverse(385.0, Some(1e-9)), None);
        assert!(e.contains("traverse"), "{e}");
        let slope = JobSpec::Traverse {
            distance_m: 385.0,
            tolerance_m: 5.0,
            slope_deg: 31.0,
            max_hop_m: None,
            controller: None,
        };
        assert!(refused(&slope, None).contains("slope 31"));
    }

    #[test]
    fn brake_and_traverse_jobs_name_their_controller_and_unknown_kinds_are_refused() {
        let named = |kind: &str| JobSpec::Brake {
            omega_rad_s: Some(300.0),
            brake_time_s: Some(0.2),
            slope_deg: None,
            distance_m: None,
            controller: Some(kind.into()),
        };
        let hops = |kind: &str| JobSpec::Traverse {
            distance_m: 385.0,
            tolerance_m: 5.0,
            slope_deg: 0.0,
            max_hop_m: None,
            controller: Some(kind.into()),
        };
        let Checked::Brake { controller, .. } = check(&named("integral"), None, None).unwrap()
        else {
            panic!("not a brake")
        };
        assert_eq!(controller.kind_name(), "integral");
        let Checked::Brake { controller, .. } = check(&named("paper"), None, None).unwrap() else {
            panic!("not a brake")
        };
        assert_eq!(controller, ControllerSpec::Paper);
        let e = refused(&named("pid"), None);
        assert!(
            e.contains("`pid`") && e.contains("paper, state-feedback or integral"),
            "{e}"
        );
        let Checked::Traverse { controller, .. } = check(&hops("integral"), None, None).unwrap()
        else {
            panic!("not a traverse")
        };
        assert_eq!(controller.kind_name(), "integral");
        assert!(refused(&hops("Integral"), None).contains("`Integral`"));
    }

    #[test]
    fn campaigns_are_refused_with_their_line_or_their_count() {
        let c = |toml: &str| JobSpec::Campaign {
            path: "/c/bad.toml".into(),
            toml: toml.into(),
        };
        let e = refused(
            &c("name = \"x\"\nslopes_deg = [0]\ndistances_m = [10]\nrepetitions = 1\nbogus = 3\n"),
            None,
        );
        assert!(e.contains("bogus") && e.contains(":5:"), "{e}");
        let distances: Vec<String> = (1..=10_000).map(|d| d.to_string()).collect();
        let e = refused(
            &c(&format!(
                "name = \"x\"\nslopes_deg = [0, 1, 2]\ndistances_m = [{}]\nrepetitions = 10000\n",
                distances.join(",")
            )),
            None,
        );
        assert!(e.contains("more than the 10000 experiments"), "{e}");
        let e = refused(
            &c("name = \"../../evil\"\nslopes_deg = [0]\ndistances_m = [10]\n"),
            None,
        );
        assert!(e.contains(":1:") && e.contains("path separator"), "{e}");
        let rel = JobSpec::Campaign {
            path: "bad.toml".into(),
            toml: String::new(),
        };
        assert!(refused(&rel, None).contains("absolute"));
        let ok = c("name = \"x\"\nslopes_deg = [0]\ndistances_m = [10]\n");
        assert!(matches!(check(&ok, None, None), Ok(Checked::Campaign(_))));
    }
}
