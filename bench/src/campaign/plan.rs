//! The resolved plan of a campaign: the ordered experiment list with ids, each point
//! planned by the model's planner (`planner = "compensated"`: by the closed-loop
//! planner of [`crate::closed_loop`], with the campaign's controller and spin-up), and
//! the points the planner refused with its reason.
use std::path::Path;

use rand::seq::SliceRandom;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::file::{Campaign, Infeasible, Order, PlannerChoice};
use hopbench_model::params::Params;
use hopbench_model::planner::{self, Plan};
use rayon::prelude::*;

use crate::closed_loop::ClosedLoop;

/// Why a campaign cannot be planned.
#[derive(Debug, thiserror::Error)]
pub enum PlanningError {
    /// The file says `infeasible = "refuse"` and these points cannot be flown.
    #[error("{} grid point(s) cannot be flown (the campaign says infeasible = \"refuse\"):\n{}",
        .0.len(), .0.iter().map(|s| format!("  {s}")).collect::<Vec<_>>().join("\n"))]
    Infeasible(Vec<SkippedPoint>),
    /// Every point was skipped: nothing would run.
    #[error("every grid point was skipped, nothing to run:\n{}",
        .0.iter().map(|s| format!("  {s}")).collect::<Vec<_>>().join("\n"))]
    Empty(Vec<SkippedPoint>),
    /// The compensated planner cannot simulate the campaign's controller.
    #[error("the compensated planner cannot simulate the campaign's controller: {0}")]
    ClosedLoop(#[source] crate::closed_loop::ClosedLoopError),
}

/// One experiment to fly.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlannedExperiment {
    /// Position in the flying order, from 0.
    pub index: usize,
    /// Unique id, e.g. `s+15_d100_r03` (slope, distance, repetition from 1).
    pub id: String,
    /// Surface slope beta, deg.
    pub slope_deg: f64,
    /// Target distance, m.
    pub distance_m: f64,
    /// Repetition of this point, from 1.
    pub repetition: u32,
    /// The planner's solution for the point.
    pub plan: Plan,
}

/// A grid point the planner cannot fly, with its reason.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkippedPoint {
    /// Surface slope beta, deg.
    pub slope_deg: f64,
    /// Target distance, m.
    pub distance_m: f64,
    /// Experiments of the point that are not flown.
    pub repetitions: u32,
    /// The planner's reason.
    pub reason: String,
}

impl std::fmt::Display for SkippedPoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} m at {:+} deg ({} experiment(s)): {}",
            self.distance_m, self.slope_deg, self.repetitions, self.reason
        )
    }
}

/// The campaign with every experiment planned, in flying order.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ResolvedPlan {
    /// The campaign as validated.
    pub campaign: Campaign,
    /// Experiments in flying order.
    pub experiments: Vec<PlannedExperiment>,
    /// Points skipped, in file order.
    pub skipped: Vec<SkippedPoint>,
}

/// Id of repetition `rep` (from 1) of the point (`slope_deg`, `distance_m`).
pub fn experiment_id(slope_deg: f64, distance_m: f64, rep: u32) -> String {
    format!("s{slope_deg:+}_d{distance_m}_r{rep:02}")
}

/// The grid order of (point index, repetition from 1): point by point in file
/// order, each point's repetitions together; shuffled with the seed when asked.
pub fn flying_order(campaign: &Campaign) -> Vec<(usize, u32)> {
    let mut order: Vec<(usize, u32)> = campaign
        .points
        .iter()
        .enumerate()
        .flat_map(|(i, p)| (1..=p.repetitions).map(move |r| (i, r)))
        .collect();
    if campaign.order == Order::Shuffled {
        let mut rng = ChaCha8Rng::seed_from_u64(campaign.seed);
        order.shuffle(&mut rng);
    }
    order
}

impl ResolvedPlan {
    /// Plans every point of `campaign` with `params`; skips or refuses the points
    /// the planner cannot fly, as the campaign says.
    pub fn resolve(campaign: &Campaign, params: &Params) -> Result<Self, PlanningError> {
        let mode = campaign.planner;
        let closed = match mode {
            PlannerChoice::Compensated => Some(
                ClosedLoop::new(params, &campaign.controller).map_err(PlanningError::ClosedLoop)?,
            ),
            PlannerChoice::Paper => None,
        };
        let planned: Vec<Result<Plan, String>> = campaign
            .points
            .par_iter()
            .map(|p| match &closed {
                Some(l) => l
                    .plan(p.distance_m, p.slope_deg, &campaign.spin_up)
                    .map_err(|e| e.to_string()),
                None => planner::plan(params, p.distance_m, p.slope_deg, mode)
                    .map_err(|e| e.to_string()),
            })
            .collect();
        let mut point_plans = Vec::with_capacity(campaign.points.len());
        let mut skipped = Vec::new();
        for (p, planned) in campaign.points.iter().zip(planned) {
            match planned {
                Ok(plan) => point_plans.push(Some(plan)),
                Err(e) => {
                    skipped.push(SkippedPoint {
                        slope_deg: p.slope_deg,
                        distance_m: p.distance_m,
                        repetitions: p.repetitions,
                        reason: e,
                    });
                    point_plans.push(None);
                }
            }
        }
        if !skipped.is_empty() && campaign.infeasible == Infeasible::Refuse {
            return Err(PlanningError::Infeasible(skipped));
        }
        let experiments: Vec<PlannedExperiment> = flying_order(campaign)
            .into_iter()
            .filter_map(|(i, rep)| {
                let plan = point_plans[i].clone()?;
                let p = &campaign.points[i];
                Some((p, rep, plan))
            })
            .enumerate()
            .map(|(index, (p, rep, plan))| PlannedExperiment {
                index,
                id: experiment_id(p.slope_deg, p.distance_m, rep),
                slope_deg: p.slope_deg,
                distance_m: p.distance_m,
                repetition: rep,
                plan,
            })
            .collect();
        if experiments.is_empty() {
            return Err(PlanningError::Empty(skipped));
        }
        Ok(ResolvedPlan {
            campaign: campaign.clone(),
            experiments,
            skipped,
        })
    }

    /// The plan as pretty JSON (stored beside the recordings as `plan.json`).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("plans serialize")
    }

    /// The plan for the terminal: one row per point (experiments, omega_f, dt, launch
    /// angle and speed, flight time), then every skipped point with its reason.
    pub fn render(&self) -> String {
        use comfy_table::{presets::UTF8_FULL_CONDENSED, Table};
        use std::fmt::Write;
        let c = &self.campaign;
        let mut out = String::new();
        let _ = writeln!(
            out,
            "campaign {}: {} experiment(s) to fly, {} skipped; order {}{}; planner {}; \
             tolerance {:.1} %; up to {} attempt(s) each",
            c.name,
            self.experiments.len(),
            self.skipped_experiments(),
            match c.order {
                Order::Grid => "grid",
                Order::Shuffled => "shuffled",
            },
            if c.order == Order::Shuffled {
                format!(" (seed {})", c.seed)
            } else {
                String::new()
            },
            match c.planner {
                PlannerChoice::Paper => "paper",
                PlannerChoice::Compensated => "compensated",
            },
            c.tolerance * 100.0,
            c.max_attempts,
        );
        if !c.notes.is_empty() {
            let _ = writeln!(out, "notes: {}", c.notes);
        }
        let mut t = Table::new();
        t.load_preset(UTF8_FULL_CONDENSED);
        t.set_header([
            "slope [deg]",
            "target [m]",
            "runs",
            "omega_f [rad/s]",
            "dt [s]",
            "launch [deg]",
            "v [cm/s]",
            "flight [s]",
        ]);
        let mut seen: Vec<(f64, f64)> = Vec::new();
        let mut rows: Vec<(&PlannedExperiment, usize)> = Vec::new();
        for e in &self.experiments {
            match seen.iter().position(|&k| k == (e.slope_deg, e.distance_m)) {
                Some(i) => rows[i].1 += 1,
                None => {
                    seen.push((e.slope_deg, e.distance_m));
                    rows.push((e, 1));
                }
            }
        }
        rows.sort_by(|a, b| {
            (a.0.slope_deg, a.0.distance_m)
                .partial_cmp(&(b.0.slope_deg, b.0.distance_m))
                .expect("finite")
        });
        let mut warnings = Vec::new();
        for (e, n) in rows {
            let p = &e.plan;
            for w in &p.warnings {
                warnings.push(format!("{:+} deg, {} m: {w}", e.slope_deg, e.distance_m));
            }
            t.add_row([
                format!("{:+}", e.slope_deg),
                format!("{}", e.distance_m),
                n.to_string(),
                format!("{:.2}", p.omega_f_rad_s),
                format!("{:.3}", p.brake_time_s),
                format!("{:.2}", p.launch_angle_deg),
                format!("{:.3}", p.launch_speed_m_s * 100.0),
                format!("{:.0}", p.flight_time_s),
            ]);
        }
        let _ = writeln!(out, "{t}");
        if !warnings.is_empty() {
            let _ = writeln!(out, "planner warnings:");
            for w in warnings {
                let _ = writeln!(out, "  {w}");
            }
        }
        if !self.skipped.is_empty() {
            let _ = writeln!(out, "skipped (the planner cannot fly them):");
            for s in &self.skipped {
                let _ = writeln!(out, "  {s}");
            }
        }
        out
    }

    /// Experiments skipped in all.
    pub fn skipped_experiments(&self) -> u32 {
        self.skipped.iter().map(|s| s.repetitions).sum()
    }
}

/// Seed of the simulated device for one attempt of one experiment: a function of the
/// campaign seed, the id and the attempt only, so results do not depend on which
/// worker flies the experiment or on an interruption and resume.
pub fn device_seed(campaign_seed: u64, id: &str, attempt: u32) -> u64 {
    let digest = super::journal::sha256_bytes(format!("{campaign_seed}/{id}/{attempt}").as_bytes());
    u64::from_str_radix(&digest[..16], 16).expect("hex digest")
}

/// Loads the robot parameters a campaign flies with: its own `robot` file, else
/// `--robot`, else the compiled-in defaults.
pub fn campaign_params(
    campaign: &Campaign,
    global_robot: Option<&Path>,
) -> Result<Params, hopbench_model::params::ParamsError> {
    Params::load_or_default(campaign.robot.as_deref().or(global_robot))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    fn campaign(text: &str) -> Campaign {
        Campaign::parse(text, Path::new("t.toml")).unwrap()
    }

    const SMALL: &str =
        "name = \"s\"\nslopes_deg = [0, 10]\ndistances_m = [10, 30]\nrepetitions = 3\n";

    #[test]
    fn ids_are_readable_and_unique() {
        assert_eq!(experiment_id(15.0, 100.0, 3), "s+15_d100_r03");
        assert_eq!(experiment_id(-2.5, 5.0, 12), "s-2.5_d5_r12");
        assert_eq!(experiment_id(0.0, 10.0, 1), "s+0_d10_r01");
        let plan = ResolvedPlan::resolve(&campaign(SMALL), &Params::default_paper()).unwrap();
        let ids: BTreeSet<_> = plan.experiments.iter().map(|e| e.id.clone()).collect();
        assert_eq!(ids.len(), 12);
    }

    #[test]
    fn grid_order_is_file_order() {
        let c = campaign(SMALL);
        let order = flying_order(&c);
        assert_eq!(order[..4], [(0, 1), (0, 2), (0, 3), (1, 1)]);
        assert_eq!(order.len(), 12);
    }

    #[test]
    fn shuffled_order_depends_only_on_the_seed() {
        let text = |seed: u64| format!("{SMALL}order = \"shuffled\"\nseed = {seed}\n");
        let a = flying_order(&campaign(&text(1)));
        let b = flying_order(&campaign(&text(1)));
        let c = flying_order(&campaign(&text(2)));
        assert_eq!(a, b);
        assert_ne!(a, c);
        let grid = flying_order(&campaign(SMALL));
        assert_ne!(a, grid);
        let mut sorted = a.clone();
        sorted.sort();
        assert_eq!(sorted, grid, "a shuffle is a permutation of the grid");
        let plan = ResolvedPlan::resolve(&campaign(&text(1)), &Params::default_paper()).unwrap();
        assert!(plan
            .experiments
            .iter()
            .enumerate()
            .all(|(i, e)| e.index == i));
    }

    #[test]
    fn paper_grid_skips_what_the_planner_refuses() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("campaigns");
        let c = Campaign::load(&dir.join("paper.toml")).unwrap();
        let params = Params::default_paper();
        let plan = ResolvedPlan::resolve(&c, &params).unwrap();
        // The planner, not this module, decides: every skipped point is one it refuses,
        // every flown one is one it accepts.
        for s in &plan.skipped {
            let err = planner::plan(&params, s.distance_m, s.slope_deg, planner::PlanMode::Paper)
                .expect_err("skipped point must be refused by the planner");
            assert_eq!(s.reason, err.to_string());
        }
        let skipped: BTreeSet<(i64, i64)> = plan
            .skipped
            .iter()
            .map(|s| (s.slope_deg as i64, s.distance_m as i64))
            .collect();
        assert!(skipped.contains(&(-30, 100)), "{skipped:?}");
        assert!(skipped.contains(&(-25, 100)), "{skipped:?}");
        assert_eq!(
            plan.experiments.len() + plan.skipped_experiments() as usize,
            1092
        );
        // Refusing instead names the same points.
        let mut refuse = c.clone();
        refuse.infeasible = Infeasible::Refuse;
        match ResolvedPlan::resolve(&refuse, &params) {
            Err(PlanningError::Infeasible(points)) => assert_eq!(points, plan.skipped),
            other => panic!("expected a refusal, got {other:?}"),
        }
    }

    #[test]
    fn all_skipped_is_an_error() {
        let c = campaign(
            "name = \"x\"\nslopes_deg = [-30]\ndistances_m = [100000]\ninfeasible = \"skip\"\n",
        );
        assert!(matches!(
            ResolvedPlan::resolve(&c, &Params::default_paper()),
            Err(PlanningError::Empty(_))
        ));
    }

    #[test]
    fn device_seeds_differ_per_attempt_and_id() {
        assert_eq!(device_seed(1, "a", 1), device_seed(1, "a", 1));
        assert_ne!(device_seed(1, "a", 1), device_seed(1, "a", 2));
        assert_ne!(device_seed(1, "a", 1), device_seed(1, "b", 1));
        assert_ne!(device_seed(1, "a", 1), device_seed(2, "a", 1));
    }
}
