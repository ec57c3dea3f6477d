//! A traverse: a long distance flown hop after hop on the device, each hop planned
//! from where the replay of the previous hop's recording says it landed, until the
//! robot is within the tolerance of the goal or the hops run out.
use std::path::{Path, PathBuf};

use serde::Serialize;
use tokio_util::sync::CancellationToken;

use super::file::{ControllerSpec, SpinUp};
use super::flight::{spec_for_plan, FlightError, Flyer, Target};
use super::journal::{sha256_file, AttemptVerdict};
use super::plan::device_seed;
use super::runner::attempt_verdict;
use crate::model::params::Params;
use crate::model::planner::{plan_traverse, replan_from, PlanError, PlanMode, TraversePlan};
use crate::recording::Outcome;
use crate::replay::{self, ReplayOptions};

/// Why a traverse could not go on.
#[derive(Debug, thiserror::Error)]
pub enum TraverseError {
    /// The planner refused the traverse or a hop of it.
    #[error("planning: {0}")]
    Plan(#[from] PlanError),
    /// The device or the recorder failed.
    #[error(transparent)]
    Flight(#[from] FlightError),
    /// The output folder is unusable.
    #[error("{path}: {reason}")]
    Out {
        /// The folder or file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A hop stayed invalid after every attempt: its landing is unknown.
    #[error("hop {hop} has no valid landing after {attempts} attempt(s): {reason}")]
    NoLanding {
        /// Hop number, from 1.
        hop: u32,
        /// Attempts made.
        attempts: u32,
        /// The last reason.
        reason: String,
    },
    /// The replay of a hop's recording failed.
    #[error("replay: {0}")]
    Replay(#[from] replay::ReplayError),
    /// No runtime could be started.
    #[error("cannot start a runtime: {0}")]
    Runtime(String),
}

/// What to fly.
#[derive(Debug, Clone)]
pub struct TraverseOptions {
    /// Goal, m from the start.
    pub distance_m: f64,
    /// Done when the landing is within this of the goal, m.
    pub tolerance_m: f64,
    /// Ground slope in the forward direction, deg.
    pub slope_deg: f64,
    /// Longest single hop, m.
    pub max_hop_m: f64,
    /// Most hops flown.
    pub max_hops: u32,
    /// Attempts per hop (an invalid recording has no landing).
    pub attempts: u32,
    /// Planner.
    pub mode: PlanMode,
    /// Controller.
    pub controller: ControllerSpec,
    /// Spin-up profile.
    pub spin_up: SpinUp,
    /// Telemetry decimation.
    pub decimation: u16,
    /// Seed of the simulated devices.
    pub seed: u64,
    /// Output folder.
    pub out: PathBuf,
}

/// One hop flown.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HopResult {
    /// Hop number, from 1.
    pub hop: u32,
    /// Recording, relative to the output folder.
    pub file: String,
    /// Its SHA-256.
    pub sha256: String,
    /// Attempt that gave the landing.
    pub attempt: u32,
    /// Position the hop started from, m.
    pub from_m: f64,
    /// Hop distance planned, m.
    pub target_m: f64,
    /// True when the hop goes back towards the goal after an overshoot.
    pub backwards: bool,
    /// Slope as seen in the hop's direction, deg.
    pub slope_deg: f64,
    /// Planned omega_f, rad/s.
    pub omega_f_rad_s: f64,
    /// Planned braking time, s.
    pub brake_time_s: f64,
    /// Hop distance the replay gives for the recorded response, m.
    pub landing_m: f64,
    /// Its relative error against the hop's target.
    pub rel_error: Option<f64>,
    /// Replay verdict of the hop against its own target.
    pub verdict: AttemptVerdict,
    /// Position after the hop, m from the start (the running total).
    pub total_m: f64,
    /// Left to the goal after the hop, m (negative past it).
    pub remaining_m: f64,
}

/// The traverse as flown.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TraverseResult {
    /// Goal, m.
    pub distance_m: f64,
    /// Tolerance, m.
    pub tolerance_m: f64,
    /// Ground slope, deg.
    pub slope_deg: f64,
    /// Longest hop, m.
    pub max_hop_m: f64,
    /// The plan before the first hop.
    pub initial_plan: TraversePlan,
    /// The hops flown.
    pub hops: Vec<HopResult>,
    /// Final position, m.
    pub position_m: f64,
    /// Whether the final position is within the tolerance of the goal.
    pub reached: bool,
    /// Set when a shutdown request ended the traverse.
    pub interrupted: bool,
    /// Device time of all attempts, s.
    pub device_time_s: f64,
}

/// Flies the traverse on `target`. `on_hop` is called after every hop (for the
/// terminal); `shutdown` stops the motor and ends the traverse.
pub fn run_traverse(
    params: &Params,
    options: &TraverseOptions,
    target: Target,
    shutdown: &CancellationToken,
    mut on_hop: impl FnMut(&HopResult),
) -> Result<TraverseResult, TraverseError> {
    let initial = plan_traverse(
        params,
        options.distance_m,
        options.slope_deg,
        options.max_hop_m,
        options.tolerance_m,
        options.mode,
    )?;
    prepare_out(&options.out)?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| TraverseError::Runtime(e.to_string()))?;
    let mut flyer = Flyer::new(target, params.clone(), &options.controller)?;
    let replay_options = ReplayOptions {
        params: params.clone(),
        threads: Some(1),
        ..ReplayOptions::default()
    };
    let mut result = TraverseResult {
        distance_m: options.distance_m,
        tolerance_m: options.tolerance_m,
        slope_deg: options.slope_deg,
        max_hop_m: options.max_hop_m,
        initial_plan: initial.clone(),
        hops: Vec::new(),
        position_m: 0.0,
        reached: false,
        interrupted: false,
        device_time_s: 0.0,
    };
    let mut plan = initial;
    let mut hop_no = 0u32;
    while let Some(next) = plan.hops.first().cloned() {
        if hop_no >= options.max_hops || shutdown.is_cancelled() {
            break;
        }
        hop_no += 1;
        let id = format!("hop{hop_no:02}");
        let spec = spec_for_plan(&id, &next.plan, &options.spin_up, options.decimation);
        let mut landing = None;
        let mut last_reason = String::new();
        for attempt in 1..=options.attempts.max(1) {
            let file = if attempt == 1 {
                format!("{id}.mcap")
            } else {
                format!("{id}.a{attempt}.mcap")
            };
            let path = options.out.join(&file);
            let seed = device_seed(options.seed, &id, attempt);
            let outcome = rt.block_on(flyer.fly(&spec, seed, &path, shutdown))?;
            result.device_time_s += outcome.duration_s;
            if shutdown.is_cancelled() {
                result.interrupted = true;
                break;
            }
            let scored = replay::score_file(&path, &replay_options)?;
            let r = scored.experiments.into_iter().find(|r| r.id == id);
            match r {
                Some(r) if outcome.outcome == Outcome::Completed && r.distance_m.is_some() => {
                    landing = Some((file, attempt, r));
                    break;
                }
                Some(r) => {
                    last_reason = outcome
                        .reason
                        .clone()
                        .or(r.reason)
                        .unwrap_or_else(|| "invalid".into())
                }
                None => last_reason = "the recording holds no experiment record".into(),
            }
        }
        if result.interrupted {
            break;
        }
        let Some((file, attempt, r)) = landing else {
            return Err(TraverseError::NoLanding {
                hop: hop_no,
                attempts: options.attempts.max(1),
                reason: last_reason,
            });
        };
        let landed = r.distance_m.expect("checked above");
        let sign = if next.backwards { -1.0 } else { 1.0 };
        let position = result.position_m + sign * landed;
        let hop = HopResult {
            hop: hop_no,
            sha256: sha256_file(&options.out.join(&file)).map_err(|e| TraverseError::Out {
                path: options.out.join(&file),
                reason: e.to_string(),
            })?,
            file,
            attempt,
            from_m: result.position_m,
            target_m: next.plan.distance_m,
            backwards: next.backwards,
            slope_deg: next.plan.slope_deg,
            omega_f_rad_s: next.plan.omega_f_rad_s,
            brake_time_s: next.plan.brake_time_s,
            landing_m: landed,
            rel_error: r.rel_error,
            verdict: attempt_verdict(r.verdict),
            total_m: position,
            remaining_m: options.distance_m - position,
        };
        on_hop(&hop);
        result.position_m = position;
        result.hops.push(hop);
        plan = replan_from(params, &plan, position)?;
    }
    result.reached = (options.distance_m - result.position_m).abs() <= options.tolerance_m;
    Ok(result)
}

/// Creates the output folder; refuses one that already holds recordings.
fn prepare_out(out: &Path) -> Result<(), TraverseError> {
    let err = |reason: String| TraverseError::Out {
        path: out.to_path_buf(),
        reason,
    };
    std::fs::create_dir_all(out).map_err(|e| err(e.to_string()))?;
    let taken = std::fs::read_dir(out)
        .map_err(|e| err(e.to_string()))?
        .filter_map(Result::ok)
        .any(|e| {
            let name = e.file_name();
            let name = name.to_string_lossy();
            name.ends_with(".mcap") || name.ends_with(".mcap.partial")
        });
    if taken {
        return Err(err(
            "already holds recordings; choose an empty --out folder".into(),
        ));
    }
    Ok(())
}
