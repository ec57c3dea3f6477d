//! A traverse: a long distance flown hop after hop on the device, each hop planned
//! from where the replay of the previous hop's recording says it landed, until the
//! robot is within the tolerance of the goal or the hops run out.
//!
//! A traverse is resumable the way a campaign is: its output folder is a run folder
//! ([`super::run_folder`]) holding the traverse parameters ([`PARAMETERS_FILE`], its
//! key input) and the journal, one entry per finished hop attempt with the checksum
//! of its recording. A resume checks the parameters and the recordings, recovers every
//! journaled landing by replaying its recording, and flies on from the next hop.
//! Device seeds depend only on the traverse seed, the hop and the attempt, so a
//! resumed traverse flies the same hops as an uninterrupted one.
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tokio_util::sync::CancellationToken;

use super::file::{ControllerSpec, SpinUp};
use super::flight::{spec_for_plan, FlightError, Flyer, Target};
use super::journal::{
    sha256_bytes, sha256_file, AttemptVerdict, Journal, JournalEntry, JournalError, RunKind,
};
use super::plan::device_seed;
use super::progress::{Progress, Step};
use super::run_folder::{self, OpenedRun, RunFolderError, RunInputs, StoredInput};
use super::runner::attempt_verdict;
use crate::replay::{self, ReplayOptions};
use hopbench_model::params::Params;
use hopbench_model::planner::{plan_traverse, replan_from, PlanError, PlanMode, TraversePlan};
use hopbench_recording::Outcome;

/// File name of the traverse parameters inside the output folder.
pub const PARAMETERS_FILE: &str = "traverse.json";

/// Why a traverse could not go on.
#[derive(Debug, thiserror::Error)]
pub enum TraverseError {
    /// The planner refused the traverse or a hop of it.
    #[error("planning: {0}")]
    Plan(#[from] PlanError),
    /// The device or the recorder failed.
    #[error(transparent)]
    Flight(#[from] FlightError),
    /// The output folder is unusable (see [`run_folder`]).
    #[error(transparent)]
    Folder(#[from] RunFolderError),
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
    Runtime(#[source] std::io::Error),
    /// The journal could not be used.
    #[error(transparent)]
    Journal(#[from] JournalError),
    /// `resume` with parameters other than the ones the traverse was started with.
    #[error(
        "cannot resume {out}: the traverse there was started with other parameters \
         ({changes}); resume with the same ones or choose another --out"
    )]
    ParametersChanged {
        /// The output folder.
        out: PathBuf,
        /// Each parameter that differs, with its stored and its requested value.
        changes: String,
    },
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
    /// Continue the traverse journaled in `out` instead of starting a new one.
    pub resume: bool,
}

/// What a traverse is flown with, stored in its folder so that a resume can refuse
/// other parameters (a changed goal, slope, tolerance, hop limit, planner,
/// controller, seed or robot would give other hops).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TraverseParameters {
    /// Goal, m.
    pub distance_m: f64,
    /// Ground slope, deg.
    pub slope_deg: f64,
    /// Tolerance, m.
    pub tolerance_m: f64,
    /// Longest hop, m.
    pub max_hop_m: f64,
    /// Planner.
    pub mode: PlanMode,
    /// Controller configured for every hop (its kind and design targets).
    pub controller: ControllerSpec,
    /// Seed of the simulated devices.
    pub seed: u64,
    /// SHA-256 of the robot parameters (as TOML).
    pub robot_sha256: String,
}

impl TraverseParameters {
    /// The parameters of `options` flown with the robot `params`.
    pub fn new(params: &Params, options: &TraverseOptions) -> Self {
        TraverseParameters {
            distance_m: options.distance_m,
            slope_deg: options.slope_deg,
            tolerance_m: options.tolerance_m,
            max_hop_m: options.max_hop_m,
            mode: options.mode,
            controller: options.controller,
            seed: options.seed,
            robot_sha256: sha256_bytes(params.to_toml_string().as_bytes()),
        }
    }

    /// The JSON text stored in the folder.
    pub fn to_json(&self) -> String {
        let mut text = serde_json::to_string_pretty(self).expect("parameters serialize");
        text.push('\n');
        text
    }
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
    /// True when the hop was flown before a resume and taken from the journal.
    pub resumed: bool,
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
    /// Device time of the attempts flown by this run (not the resumed ones), s.
    pub device_time_s: f64,
    /// Hops taken from the journal of an earlier run.
    pub resumed_hops: u32,
    /// Unfinished recordings of an earlier run that were deleted to be flown again.
    pub discarded: Vec<String>,
}

/// Flies the traverse on `target`, or with `options.resume` continues the one
/// journaled in `options.out`. `on_progress` is called on this thread at the start
/// and after every hop, resumed ones included ([`Step::Hop`]); `shutdown` stops the
/// motor and ends the traverse.
pub fn run_traverse(
    params: &Params,
    options: &TraverseOptions,
    target: Target,
    shutdown: &CancellationToken,
    mut on_progress: impl FnMut(Progress<'_>),
) -> Result<TraverseResult, TraverseError> {
    let initial = plan_traverse(
        params,
        options.distance_m,
        options.slope_deg,
        options.max_hop_m,
        options.tolerance_m,
        options.mode,
    )?;
    let parameters = TraverseParameters::new(params, options);
    let (mut journal, journaled, discarded) = open_out(&options.out, &parameters, options.resume)?;
    let journaled: BTreeMap<(String, u32), JournalEntry> = journaled
        .into_iter()
        .map(|e| ((e.id.clone(), e.attempt), e))
        .collect();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(TraverseError::Runtime)?;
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
        resumed_hops: 0,
        discarded,
    };
    let mut plan = initial;
    let mut hop_no = 0u32;
    // Hops done and those the plan still holds, within the hop limit.
    let total = |done: u32, plan: &TraversePlan| {
        u64::from(done)
            + (plan.hops.len() as u64).min(u64::from(options.max_hops - done.min(options.max_hops)))
    };
    on_progress(Progress {
        done: 0,
        total: total(0, &plan),
        step: None,
    });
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
            let file = run_folder::recording_name(&id, attempt);
            let path = options.out.join(&file);
            let stored = journaled.get(&(id.clone(), attempt));
            let (outcome, outcome_reason) = match stored {
                Some(e) => (e.outcome, e.reason.clone()),
                None => {
                    let seed = device_seed(options.seed, &id, attempt);
                    let flown = rt.block_on(flyer.fly(&spec, seed, &path, shutdown))?;
                    result.device_time_s += flown.duration_s;
                    if shutdown.is_cancelled() {
                        // Cut short: not journaled, so a resume flies it again.
                        result.interrupted = true;
                        break;
                    }
                    (flown.outcome, flown.reason)
                }
            };
            let scored = replay::score_file(&path, &replay_options)?;
            let r = scored.experiments.into_iter().find(|r| r.id == id);
            if stored.is_none() {
                let (verdict, reason) = match &r {
                    Some(_) if outcome == Outcome::Aborted => {
                        (AttemptVerdict::Invalid, outcome_reason.clone())
                    }
                    Some(r) => (attempt_verdict(r.verdict), r.reason.clone()),
                    None => (
                        AttemptVerdict::Invalid,
                        Some("the recording holds no experiment record".into()),
                    ),
                };
                journal.append(&JournalEntry {
                    id: id.clone(),
                    attempt,
                    file: file.clone(),
                    sha256: sha256_file(&path)?,
                    outcome,
                    verdict,
                    reason: if verdict == AttemptVerdict::Invalid {
                        reason
                    } else {
                        None
                    },
                    settle_timeout: r.as_ref().and_then(|r| r.settle_timeout()),
                })?;
            }
            match r {
                Some(r) if outcome == Outcome::Completed && r.distance_m.is_some() => {
                    landing = Some((file, attempt, r, stored.is_some()));
                    break;
                }
                Some(r) => {
                    last_reason = outcome_reason
                        .or(r.reason)
                        .unwrap_or_else(|| "invalid".into())
                }
                None => last_reason = "the recording holds no experiment record".into(),
            }
        }
        if result.interrupted {
            break;
        }
        let Some((file, attempt, r, resumed)) = landing else {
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
            sha256: sha256_file(&options.out.join(&file))?,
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
            resumed,
        };
        result.resumed_hops += u32::from(resumed);
        result.position_m = position;
        result.hops.push(hop);
        let next_plan = replan_from(params, &plan, position);
        on_progress(Progress {
            done: u64::from(hop_no),
            total: next_plan
                .as_ref()
                .map_or(u64::from(hop_no), |p| total(hop_no, p)),
            step: result.hops.last().map(Step::Hop),
        });
        plan = next_plan?;
    }
    result.reached = (options.distance_m - result.position_m).abs() <= options.tolerance_m;
    Ok(result)
}

/// Opens the output folder through [`run_folder`]: a new traverse (an empty folder
/// gets the parameters and a new journal) or, with `resume`, the journaled one after
/// checking its parameters and recordings. Returns the journal, its entries and the
/// unfinished recordings that were deleted.
fn open_out(
    out: &Path,
    parameters: &TraverseParameters,
    resume: bool,
) -> Result<(Journal, Vec<JournalEntry>, Vec<String>), TraverseError> {
    let json = parameters.to_json();
    let inputs = RunInputs {
        kind: RunKind::Traverse,
        campaign: None,
        key: StoredInput {
            name: PARAMETERS_FILE,
            contents: json.as_bytes(),
        },
        others: &[],
    };
    match run_folder::open(out, &inputs, resume) {
        Ok(OpenedRun {
            journal,
            entries,
            discarded,
        }) => Ok((journal, entries, discarded)),
        Err(RunFolderError::InputChanged { stored, .. }) => Err(TraverseError::ParametersChanged {
            out: out.to_path_buf(),
            changes: parameter_changes(&stored, &json),
        }),
        Err(e) => Err(e.into()),
    }
}

/// Each parameter that differs between the stored and the requested JSON, named.
fn parameter_changes(stored: &str, requested: &str) -> String {
    let parse = |s: &str| {
        serde_json::from_str::<serde_json::Map<String, serde_json::Value>>(s).unwrap_or_default()
    };
    let (stored, requested) = (parse(stored), parse(requested));
    let keys: BTreeSet<&String> = stored.keys().chain(requested.keys()).collect();
    let none = serde_json::Value::Null;
    let changes: Vec<String> = keys
        .into_iter()
        .filter_map(|k| {
            let (a, b) = (
                stored.get(k).unwrap_or(&none),
                requested.get(k).unwrap_or(&none),
            );
            (a != b).then(|| format!("{k}: stored {a}, requested {b}"))
        })
        .collect();
    if changes.is_empty() {
        format!("{PARAMETERS_FILE} differs")
    } else {
        changes.join("; ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::campaign::file::{DEFAULT_CONTROLLER, DEFAULT_SPIN_UP};
    use crate::campaign::journal::JOURNAL_FILE;

    fn options(out: &Path, resume: bool) -> TraverseOptions {
        TraverseOptions {
            distance_m: 150.0,
            tolerance_m: 5.0,
            slope_deg: 0.0,
            max_hop_m: 100.0,
            max_hops: 4,
            attempts: 2,
            mode: PlanMode::Paper,
            controller: DEFAULT_CONTROLLER,
            spin_up: DEFAULT_SPIN_UP,
            decimation: 1,
            seed: 7,
            out: out.to_path_buf(),
            resume,
        }
    }

    fn fly(params: &Params, o: &TraverseOptions) -> Result<TraverseResult, TraverseError> {
        run_traverse(params, o, Target::mock(), &CancellationToken::new(), |_| {})
    }

    /// The hops without the flag that tells resumed ones apart and without the
    /// checksums (a recording holds the wall-clock time it was made).
    fn flown(r: &TraverseResult) -> Vec<HopResult> {
        r.hops
            .iter()
            .map(|h| HopResult {
                resumed: false,
                sha256: String::new(),
                ..h.clone()
            })
            .collect()
    }

    #[test]
    fn a_resume_keeps_the_journaled_hops_and_flies_the_rest_the_same() {
        let params = Params::default_paper();
        let dir = tempfile::tempdir().unwrap();
        let mut reports = Vec::new();
        let whole = run_traverse(
            &params,
            &options(&dir.path().join("whole"), false),
            Target::mock(),
            &CancellationToken::new(),
            |p| {
                let hop = p.step.map(|s| match s {
                    Step::Hop(h) => h.hop,
                    Step::Attempt { .. } => panic!("a traverse has no campaign attempts"),
                });
                reports.push((p.done, p.total, hop));
            },
        )
        .unwrap();
        assert!(whole.hops.len() >= 2, "{:?}", whole.hops);
        assert!(whole.reached);
        // A report at the start, with the initial plan's hops, then one per hop.
        let n = whole.hops.len() as u64;
        assert_eq!(reports.len() as u64, n + 1);
        assert_eq!(reports[0], (0, whole.initial_plan.hops.len() as u64, None));
        for (i, r) in reports.iter().enumerate().skip(1) {
            assert_eq!((r.0, r.2), (i as u64, Some(i as u32)));
        }
        assert_eq!(reports.last().map(|r| r.1), Some(n), "done once reached");

        // The same traverse, cut after its first hop: a later hop half written.
        let cut = dir.path().join("cut");
        fly(&params, &options(&cut, false)).unwrap();
        let journal = cut.join(JOURNAL_FILE);
        let text = std::fs::read_to_string(&journal).unwrap();
        let kept: Vec<&str> = text.lines().take(2).collect();
        std::fs::write(&journal, format!("{}\n", kept.join("\n"))).unwrap();
        let first = &whole.hops[0];
        let first_bytes = std::fs::read(cut.join(&first.file)).unwrap();
        for h in &whole.hops[1..] {
            std::fs::remove_file(cut.join(&h.file)).unwrap();
        }
        std::fs::write(cut.join("hop02.mcap.partial"), b"torn").unwrap();

        let again = fly(&params, &options(&cut, true)).unwrap();
        assert_eq!(flown(&again), flown(&whole));
        assert_eq!(again.resumed_hops, 1);
        assert!(again.hops[0].resumed && !again.hops[1].resumed);
        assert_eq!(again.discarded, ["hop02.mcap.partial"]);
        assert_eq!(std::fs::read(cut.join(&first.file)).unwrap(), first_bytes);
        assert_eq!(again.hops[0].sha256, sha256_bytes(&first_bytes));
        assert_eq!(again.position_m, whole.position_m);
        assert_eq!(again.reached, whole.reached);
        // Every hop is journaled once.
        let entries = Journal::read(&journal).unwrap().entries;
        let ids: BTreeSet<(&str, u32)> =
            entries.iter().map(|e| (e.id.as_str(), e.attempt)).collect();
        assert_eq!(ids.len(), entries.len());
        assert_eq!(
            entries.iter().filter(|e| e.attempt == 1).count(),
            whole.hops.len()
        );

        // A finished traverse resumed again flies nothing.
        let done = fly(&params, &options(&cut, true)).unwrap();
        assert_eq!(done.resumed_hops as usize, whole.hops.len());
        assert_eq!(done.device_time_s, 0.0);
    }

    #[test]
    fn a_resume_refuses_other_parameters_changed_recordings_and_no_journal() {
        let params = Params::default_paper();
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("t");
        let mut first = options(&out, false);
        first.max_hops = 1;
        let r = fly(&params, &first).unwrap();
        assert_eq!(r.hops.len(), 1);

        // A new traverse in a journaled folder.
        match fly(&params, &first) {
            Err(TraverseError::Folder(RunFolderError::Journal(JournalError::Exists(_)))) => {}
            other => panic!("expected the folder to be refused, got {other:?}"),
        }
        // Other parameters, each named.
        let mut other = options(&out, true);
        other.slope_deg = 2.0;
        other.tolerance_m = 1.0;
        match fly(&params, &other) {
            Err(e @ TraverseError::ParametersChanged { .. }) => {
                let text = e.to_string();
                assert!(
                    text.contains("slope_deg: stored 0.0, requested 2.0"),
                    "{text}"
                );
                assert!(text.contains("tolerance_m"), "{text}");
                assert!(!text.contains("distance_m"), "{text}");
            }
            other => panic!("expected changed parameters, got {other:?}"),
        }
        let mut robot = params.clone();
        robot.robot.platform_mass_kg *= 1.01;
        match fly(&robot, &options(&out, true)) {
            Err(e @ TraverseError::ParametersChanged { .. }) => {
                assert!(e.to_string().contains("robot_sha256"), "{e}");
            }
            other => panic!("expected a changed robot, got {other:?}"),
        }
        // A journaled recording that changed.
        let file = out.join(&r.hops[0].file);
        let mut bytes = std::fs::read(&file).unwrap();
        bytes.push(0);
        std::fs::write(&file, bytes).unwrap();
        match fly(&params, &options(&out, true)) {
            Err(TraverseError::Folder(RunFolderError::RecordingChanged(p))) => {
                assert_eq!(p, file)
            }
            other => panic!("expected a changed recording, got {other:?}"),
        }
        // Nothing to resume.
        match fly(&params, &options(&dir.path().join("empty"), true)) {
            Err(TraverseError::Folder(RunFolderError::Journal(JournalError::Missing(_)))) => {}
            other => panic!("expected nothing to resume, got {other:?}"),
        }
    }

    /// Rewrites the header of the journal in `out` with `edit`.
    fn edit_header(out: &Path, edit: impl FnOnce(&mut serde_json::Map<String, serde_json::Value>)) {
        let journal = out.join(JOURNAL_FILE);
        let text = std::fs::read_to_string(&journal).unwrap();
        let (first, rest) = text.split_once('\n').unwrap();
        let mut header: serde_json::Map<String, serde_json::Value> =
            serde_json::from_str(first).unwrap();
        edit(&mut header);
        let first = serde_json::Value::Object(header);
        std::fs::write(&journal, format!("{first}\n{rest}")).unwrap();
    }

    #[test]
    fn a_journal_from_before_the_header_kind_resumes_and_a_campaign_journal_is_refused() {
        let params = Params::default_paper();
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("t");
        let mut first = options(&out, false);
        first.max_hops = 1;
        let r = fly(&params, &first).unwrap();
        assert_eq!(r.hops.len(), 1);
        // The header as traverses wrote it before it had a kind: a campaign name
        // "traverse" under a campaign tag.
        edit_header(&out, |h| {
            assert_eq!(h.remove("run"), Some("traverse".into()));
            assert!(!h.contains_key("campaign"));
            h.insert("kind".into(), "campaign".into());
            h.insert(
                "campaign".into(),
                crate::campaign::journal::LEGACY_TRAVERSE_NAME.into(),
            );
        });
        let mut more = options(&out, true);
        more.max_hops = 2;
        let again = fly(&params, &more).unwrap();
        assert_eq!(again.resumed_hops, 1);
        assert_eq!(again.hops.len(), 2, "{:?}", again.hops);
        assert!(!again.hops[1].resumed);

        // A folder whose journal says it holds a campaign.
        edit_header(&out, |h| {
            h.insert("kind".into(), "header".into());
            h.insert("run".into(), "campaign".into());
            h.insert("campaign".into(), "quick".into());
        });
        match fly(&params, &options(&out, true)) {
            Err(e @ TraverseError::Folder(RunFolderError::WrongKind { .. })) => {
                assert!(e.to_string().contains("belongs to a campaign"), "{e}")
            }
            other => panic!("expected a campaign folder to be refused, got {other:?}"),
        }
    }
}
