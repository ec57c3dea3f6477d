//! The campaign file (TOML): what a campaign flies, in which order, and how.
//!
//! A campaign is either a grid (`slopes_deg` x `distances_m` x `repetitions`) or an
//! explicit list of `[[experiment]]` tables. Everything else (controller, spin-up,
//! telemetry, retries, what to do with points the planner cannot fly) has defaults.
//! A file is checked completely before anything moves: an unknown key, a value out
//! of range or a malformed list is refused with its line, column and the reason.
//!
//! Two checks bound what a file can ask for, both before any point is made: the
//! experiments are counted (checked multiplication of the grid, or a running sum
//! of the tables' repetitions) against [`DEFAULT_MAX_EXPERIMENTS`], which a file
//! may raise with `max_experiments = N` up to [`MAX_EXPERIMENTS_CEILING`]; and the
//! `name`, which names the run folder, must be one plain file name
//! ([`check_name`]).
use std::ops::Range;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use toml::Spanned;

/// Steepest slope a campaign may ask for, deg (either sign); the paper's range.
pub const MAX_SLOPE_DEG: f64 = 30.0;

/// Experiments a campaign may hold unless its file sets `max_experiments`: ten
/// times the paper's 1092.
pub const DEFAULT_MAX_EXPERIMENTS: u64 = 10_000;
/// Highest `max_experiments` a campaign file may set. A campaign's plan, journal
/// and report are held in memory and its plan is stored as `plan.json` (665 bytes
/// an experiment for `paper.toml`), so 100000 experiments keep that near 70 MB.
pub const MAX_EXPERIMENTS_CEILING: u64 = 100_000;

/// Why a campaign file was refused.
#[derive(Debug, thiserror::Error)]
pub enum CampaignFileError {
    /// The file could not be read.
    #[error("cannot read campaign file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// What the system said.
        source: std::io::Error,
    },
    /// The file is not a valid campaign: where and why.
    #[error("{path}:{line}:{column}: {reason}")]
    Invalid {
        /// The file (or `<campaign>` for text without a file).
        path: PathBuf,
        /// Line of the offending text, from 1.
        line: usize,
        /// Column of the offending text, from 1.
        column: usize,
        /// What is wrong.
        reason: String,
    },
}

impl CampaignFileError {
    /// The line the error points at, if it is an [`CampaignFileError::Invalid`].
    pub fn line(&self) -> Option<usize> {
        match self {
            CampaignFileError::Invalid { line, .. } => Some(*line),
            CampaignFileError::Read { .. } => None,
        }
    }
}

/// Order in which the experiments are flown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Order {
    /// Slope by slope, distance by distance, repetition by repetition (file order).
    #[default]
    Grid,
    /// A seeded shuffle of the grid order, so drifts of the bench do not alias
    /// with slope or distance.
    Shuffled,
}

/// Which planner solution is flown (the model's [`PlanMode`], named as campaign
/// files write it).
pub use hopbench_model::planner::PlanMode as PlannerChoice;

/// What happens to grid points the planner cannot fly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Infeasible {
    /// Refuse the whole campaign, naming the points.
    #[default]
    Refuse,
    /// Skip them; the plan and the report list them with the planner's reason.
    Skip,
}

pub use hopbench_model::experiment::{ControllerSpec, SpinUpProfile as SpinUp};

/// One experiment point (slope, distance), possibly repeated.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Point {
    /// Surface slope beta, deg.
    pub slope_deg: f64,
    /// Target distance, m.
    pub distance_m: f64,
    /// Repetitions of this point.
    pub repetitions: u32,
}

/// A validated campaign.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Campaign {
    /// Name (used for the output folder by default).
    pub name: String,
    /// Free text for the operator's log.
    pub notes: String,
    /// Robot file, resolved against the campaign file's folder; `None` for the
    /// `--robot` option or the compiled-in defaults.
    pub robot: Option<PathBuf>,
    /// The points in file order (grid: slope-major, then distance).
    pub points: Vec<Point>,
    /// Flying order.
    pub order: Order,
    /// Seed of the shuffle and of simulated devices.
    pub seed: u64,
    /// Planner solution flown.
    pub planner: PlannerChoice,
    /// What to do with points the planner cannot fly.
    pub infeasible: Infeasible,
    /// Relative tolerance of the score (0.10 = 10 %).
    pub tolerance: f64,
    /// Controller configured on the device.
    pub controller: ControllerSpec,
    /// Spin-up, hold and settle.
    pub spin_up: SpinUp,
    /// Telemetry decimation (1 = every 2 kHz sample).
    pub decimation: u32,
    /// Attempts per experiment in all (1 = never retry an invalid experiment).
    pub max_attempts: u32,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCampaign {
    name: Spanned<String>,
    #[serde(default)]
    notes: String,
    robot: Option<PathBuf>,
    slopes_deg: Option<Spanned<Vec<Spanned<f64>>>>,
    distances_m: Option<Spanned<Vec<Spanned<f64>>>>,
    repetitions: Option<Spanned<i64>>,
    experiment: Option<Spanned<Vec<Spanned<RawExperiment>>>>,
    max_experiments: Option<Spanned<i64>>,
    #[serde(default)]
    order: Order,
    seed: Option<Spanned<i64>>,
    #[serde(default)]
    planner: PlannerChoice,
    #[serde(default)]
    infeasible: Infeasible,
    tolerance: Option<Spanned<f64>>,
    controller: Option<Spanned<RawController>>,
    spin_up: Option<Spanned<RawSpinUp>>,
    telemetry: Option<RawTelemetry>,
    retry: Option<RawRetry>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawExperiment {
    slope_deg: Spanned<f64>,
    distance_m: Spanned<f64>,
    repetitions: Option<Spanned<i64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawController {
    kind: Option<Spanned<String>>,
    settling_time_s: Option<Spanned<f64>>,
    overshoot_pct: Option<Spanned<f64>>,
    k1: Option<f64>,
    k2: Option<f64>,
    g: Option<f64>,
    ki: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSpinUp {
    ramp_rad_s2: Option<Spanned<f64>>,
    hold_s: Option<Spanned<f64>>,
    settle_tolerance_rad_s: Option<Spanned<f64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTelemetry {
    decimation: Option<Spanned<i64>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRetry {
    max_attempts: Option<Spanned<i64>>,
}

/// Default controller design target: the paper's (0.1 s, 0 %).
pub const DEFAULT_CONTROLLER: ControllerSpec = ControllerSpec::DEFAULT;
/// Default spin-up ([`SpinUp::DEFAULT`]).
pub const DEFAULT_SPIN_UP: SpinUp = SpinUp::DEFAULT;
/// Default relative tolerance of the score: the paper's 10 %.
pub const DEFAULT_TOLERANCE: f64 = 0.10;
/// Default attempts per experiment (one retry).
pub const DEFAULT_MAX_ATTEMPTS: u32 = 2;

struct Ctx<'a> {
    path: &'a Path,
    text: &'a str,
}

impl Ctx<'_> {
    fn err(&self, span: Range<usize>, reason: impl Into<String>) -> CampaignFileError {
        let (line, column) = line_col(self.text, span.start);
        CampaignFileError::Invalid {
            path: self.path.to_path_buf(),
            line,
            column,
            reason: reason.into(),
        }
    }
}

/// Offset of the innermost `[` still open at byte offset `at` (comments and
/// strings are not parsed: this only refines the position of a parse error).
fn open_bracket_before(text: &str, at: usize) -> Option<usize> {
    let mut depth = 0usize;
    for (i, c) in text[..at.min(text.len())].char_indices().rev() {
        match c {
            ']' => depth += 1,
            '[' if depth == 0 => return Some(i),
            '[' => depth -= 1,
            _ => {}
        }
    }
    None
}

/// Line and column (both from 1) of byte offset `at` in `text`.
pub fn line_col(text: &str, at: usize) -> (usize, usize) {
    let at = at.min(text.len());
    let before = &text[..at];
    let line = before.matches('\n').count() + 1;
    let column = before.rfind('\n').map_or(at, |nl| at - nl - 1) + 1;
    (line, column)
}

impl Campaign {
    /// Reads and validates the campaign file at `path`; a relative `robot` path is
    /// resolved against the file's folder.
    pub fn load(path: &Path) -> Result<Self, CampaignFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| CampaignFileError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let mut campaign = Self::parse(&text, path)?;
        if let Some(robot) = &campaign.robot {
            if robot.is_relative() {
                let base = path.parent().unwrap_or(Path::new("."));
                campaign.robot = Some(base.join(robot));
            }
        }
        Ok(campaign)
    }

    /// Parses and validates campaign text; `path` only names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, CampaignFileError> {
        let cx = Ctx { path, text };
        let raw: RawCampaign = toml::from_str(text).map_err(|e| {
            let mut span = e.span().unwrap_or(0..0);
            let message = e.message().trim().replace('\n', ": ");
            if message.starts_with("invalid array") {
                // The parser notices an unclosed list where the next item should be;
                // the operator wants the line where the list starts.
                if let Some(open) = open_bracket_before(text, span.start) {
                    span = open..open;
                }
            }
            cx.err(span, message)
        })?;

        let name = raw.name.get_ref().trim().to_string();
        if let Err(rule) = check_name(&name) {
            return Err(cx.err(raw.name.span(), format!("name {name:?} {rule}")));
        }
        let limit = experiment_limit(&cx, raw.max_experiments.as_ref())?;

        let points = match (&raw.experiment, &raw.slopes_deg, &raw.distances_m) {
            (Some(list), None, None) => {
                if let Some(r) = &raw.repetitions {
                    return Err(cx.err(
                        r.span(),
                        "top-level repetitions belongs to a grid; give each [[experiment]] its own",
                    ));
                }
                explicit_points(&cx, list, limit)?
            }
            (None, Some(slopes), Some(distances)) => {
                grid_points(&cx, slopes, distances, raw.repetitions.as_ref(), limit)?
            }
            (Some(list), _, _) => {
                return Err(cx.err(
                    list.span(),
                    "give either a grid (slopes_deg, distances_m) or [[experiment]] tables, not both",
                ))
            }
            (None, Some(s), None) => {
                return Err(cx.err(s.span(), "slopes_deg given without distances_m"))
            }
            (None, None, Some(d)) => {
                return Err(cx.err(d.span(), "distances_m given without slopes_deg"))
            }
            (None, None, None) => {
                return Err(cx.err(
                    0..0,
                    "no experiments: give slopes_deg, distances_m and repetitions, or [[experiment]] tables",
                ))
            }
        };

        let seed = match &raw.seed {
            Some(s) if *s.get_ref() < 0 => {
                return Err(cx.err(s.span(), "seed must be a non-negative integer"))
            }
            Some(s) => *s.get_ref() as u64,
            None if raw.order == Order::Shuffled => {
                return Err(cx.err(0..0, "order = \"shuffled\" needs a seed"))
            }
            None => 0,
        };

        let tolerance = match &raw.tolerance {
            Some(t) => {
                let v = *t.get_ref();
                if !(v > 0.0 && v < 1.0) {
                    return Err(cx.err(
                        t.span(),
                        format!("tolerance {v} must be a fraction in (0, 1), e.g. 0.10 for 10 %"),
                    ));
                }
                v
            }
            None => DEFAULT_TOLERANCE,
        };

        let controller = match &raw.controller {
            None => DEFAULT_CONTROLLER,
            Some(c) => controller_spec(&cx, c)?,
        };

        let spin_up = match &raw.spin_up {
            None => DEFAULT_SPIN_UP,
            Some(s) => {
                let r = s.get_ref();
                SpinUp {
                    ramp_rad_s2: positive(&cx, r.ramp_rad_s2.as_ref(), "ramp_rad_s2")?
                        .unwrap_or(DEFAULT_SPIN_UP.ramp_rad_s2),
                    hold_s: non_negative(&cx, r.hold_s.as_ref(), "hold_s")?
                        .unwrap_or(DEFAULT_SPIN_UP.hold_s),
                    settle_tolerance_rad_s: positive(
                        &cx,
                        r.settle_tolerance_rad_s.as_ref(),
                        "settle_tolerance_rad_s",
                    )?
                    .unwrap_or(DEFAULT_SPIN_UP.settle_tolerance_rad_s),
                }
            }
        };

        let decimation = match raw.telemetry.as_ref().and_then(|t| t.decimation.as_ref()) {
            None => 1,
            Some(d) => count(&cx, d, "telemetry decimation", 1, u16::MAX as i64)?,
        };
        let max_attempts = match raw.retry.as_ref().and_then(|r| r.max_attempts.as_ref()) {
            None => DEFAULT_MAX_ATTEMPTS,
            Some(m) => count(&cx, m, "retry max_attempts", 1, 100)?,
        };

        Ok(Campaign {
            name,
            notes: raw.notes,
            robot: raw.robot,
            points,
            order: raw.order,
            seed,
            planner: raw.planner,
            infeasible: raw.infeasible,
            tolerance,
            controller,
            spin_up,
            decimation,
            max_attempts,
        })
    }

    /// Experiments in all (points times repetitions), before skipping any.
    pub fn experiment_count(&self) -> usize {
        self.points.iter().map(|p| p.repetitions as usize).sum()
    }
}

fn slope(cx: &Ctx, s: &Spanned<f64>) -> Result<f64, CampaignFileError> {
    let v = *s.get_ref();
    if !v.is_finite() || v.abs() > MAX_SLOPE_DEG {
        return Err(cx.err(
            s.span(),
            format!("slope {v} deg is out of the range -{MAX_SLOPE_DEG}..{MAX_SLOPE_DEG} deg"),
        ));
    }
    Ok(v)
}

fn distance(cx: &Ctx, d: &Spanned<f64>) -> Result<f64, CampaignFileError> {
    let v = *d.get_ref();
    if !(v.is_finite() && v > 0.0) {
        return Err(cx.err(d.span(), format!("distance {v} m must be positive")));
    }
    Ok(v)
}

fn count(
    cx: &Ctx,
    v: &Spanned<i64>,
    what: &str,
    min: i64,
    max: i64,
) -> Result<u32, CampaignFileError> {
    let n = *v.get_ref();
    if n < min || n > max {
        return Err(cx.err(v.span(), format!("{what} {n} must be in {min}..={max}")));
    }
    Ok(n as u32)
}

fn positive(
    cx: &Ctx,
    v: Option<&Spanned<f64>>,
    what: &str,
) -> Result<Option<f64>, CampaignFileError> {
    match v {
        None => Ok(None),
        Some(s) if s.get_ref().is_finite() && *s.get_ref() > 0.0 => Ok(Some(*s.get_ref())),
        Some(s) => Err(cx.err(s.span(), format!("{what} {} must be positive", s.get_ref()))),
    }
}

fn non_negative(
    cx: &Ctx,
    v: Option<&Spanned<f64>>,
    what: &str,
) -> Result<Option<f64>, CampaignFileError> {
    match v {
        None => Ok(None),
        Some(s) if s.get_ref().is_finite() && *s.get_ref() >= 0.0 => Ok(Some(*s.get_ref())),
        Some(s) => Err(cx.err(
            s.span(),
            format!("{what} {} must not be negative", s.get_ref()),
        )),
    }
}

/// Checks a campaign name before it names a folder (`campaign-runs/NAME-TIME`):
/// one plain file name. The error is the rule it breaks.
pub fn check_name(name: &str) -> Result<(), &'static str> {
    if name.is_empty() {
        Err("must not be empty")
    } else if name.contains(['/', '\\']) {
        Err("must not contain a path separator ('/' or '\\')")
    } else if name.contains("..") {
        Err("must not contain '..'")
    } else if name == "." {
        Err("must not be '.'")
    } else if name.chars().any(char::is_control) {
        Err("must not contain control characters")
    } else if name.len() > 200 {
        Err("must be at most 200 bytes long (it names a folder)")
    } else {
        Ok(())
    }
}

/// The campaign's cap on experiments: `max_experiments` when the file sets it (at
/// most [`MAX_EXPERIMENTS_CEILING`]), else [`DEFAULT_MAX_EXPERIMENTS`].
fn experiment_limit(cx: &Ctx, v: Option<&Spanned<i64>>) -> Result<u64, CampaignFileError> {
    match v {
        None => Ok(DEFAULT_MAX_EXPERIMENTS),
        Some(m) => {
            let n = *m.get_ref();
            if n < 1 || n as u64 > MAX_EXPERIMENTS_CEILING {
                return Err(cx.err(
                    m.span(),
                    format!("max_experiments {n} must be in 1..={MAX_EXPERIMENTS_CEILING}"),
                ));
            }
            Ok(n as u64)
        }
    }
}

/// Refuses a campaign of `count` experiments (`None`: more than a `u64` holds) above
/// `limit`, pointing at `span`; counted before any point is made.
fn within_limit(
    cx: &Ctx,
    span: Range<usize>,
    what: String,
    count: Option<u64>,
    limit: u64,
) -> Result<(), CampaignFileError> {
    match count {
        Some(n) if n <= limit => Ok(()),
        _ => Err(cx.err(
            span,
            format!(
                "{what}: more than the {limit} experiments this campaign may hold; \
                 split it, or set max_experiments (at most {MAX_EXPERIMENTS_CEILING}) \
                 if the lab needs more"
            ),
        )),
    }
}

/// Checks that no value is listed twice, in O(n log n): the error points at the
/// second occurrence in the file.
fn no_duplicates(
    cx: &Ctx,
    values: &[f64],
    items: &[Spanned<f64>],
    what: &str,
    unit: &str,
) -> Result<(), CampaignFileError> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]).then(a.cmp(&b)));
    let twice = order
        .windows(2)
        .filter(|w| values[w[0]] == values[w[1]])
        .map(|w| w[1])
        .min();
    match twice {
        Some(i) => Err(cx.err(
            items[i].span(),
            format!("{what} {} {unit} is listed twice", values[i]),
        )),
        None => Ok(()),
    }
}

fn grid_points(
    cx: &Ctx,
    slopes: &Spanned<Vec<Spanned<f64>>>,
    distances: &Spanned<Vec<Spanned<f64>>>,
    repetitions: Option<&Spanned<i64>>,
    limit: u64,
) -> Result<Vec<Point>, CampaignFileError> {
    if slopes.get_ref().is_empty() {
        return Err(cx.err(slopes.span(), "slopes_deg is an empty list"));
    }
    if distances.get_ref().is_empty() {
        return Err(cx.err(distances.span(), "distances_m is an empty list"));
    }
    let reps = match repetitions {
        Some(r) => count(cx, r, "repetitions", 1, 10_000)?,
        None => 1,
    };
    let (n_s, n_d) = (
        slopes.get_ref().len() as u64,
        distances.get_ref().len() as u64,
    );
    within_limit(
        cx,
        slopes.span(),
        format!("a grid of {n_s} slopes x {n_d} distances x {reps} repetitions"),
        n_s.checked_mul(n_d)
            .and_then(|n| n.checked_mul(u64::from(reps))),
        limit,
    )?;
    let ss = slopes
        .get_ref()
        .iter()
        .map(|s| slope(cx, s))
        .collect::<Result<Vec<_>, _>>()?;
    no_duplicates(cx, &ss, slopes.get_ref(), "slope", "deg")?;
    let ds = distances
        .get_ref()
        .iter()
        .map(|d| distance(cx, d))
        .collect::<Result<Vec<_>, _>>()?;
    no_duplicates(cx, &ds, distances.get_ref(), "distance", "m")?;
    Ok(ss
        .iter()
        .flat_map(|&s| {
            ds.iter().map(move |&d| Point {
                slope_deg: s,
                distance_m: d,
                repetitions: reps,
            })
        })
        .collect())
}

fn explicit_points(
    cx: &Ctx,
    list: &Spanned<Vec<Spanned<RawExperiment>>>,
    limit: u64,
) -> Result<Vec<Point>, CampaignFileError> {
    if list.get_ref().is_empty() {
        return Err(cx.err(list.span(), "the experiment list is empty"));
    }
    let mut total = 0u64;
    for e in list.get_ref() {
        let reps = e.get_ref().repetitions.as_ref().map_or(1, |r| *r.get_ref());
        // A negative count is refused with its line below; here it only adds 0.
        total = total.saturating_add(u64::try_from(reps).unwrap_or(0));
        within_limit(
            cx,
            e.span(),
            format!("the [[experiment]] tables up to this one hold {total} experiments"),
            Some(total),
            limit,
        )?;
    }
    list.get_ref()
        .iter()
        .map(|e| {
            let e = e.get_ref();
            Ok(Point {
                slope_deg: slope(cx, &e.slope_deg)?,
                distance_m: distance(cx, &e.distance_m)?,
                repetitions: match &e.repetitions {
                    Some(r) => count(cx, r, "repetitions", 1, 10_000)?,
                    None => 1,
                },
            })
        })
        .collect()
}

/// The controller kinds a campaign file may name, as `[controller] kind` writes them.
pub const CONTROLLER_KINDS: [&str; 3] = ["paper", "state-feedback", "integral"];

fn controller_spec(
    cx: &Ctx,
    c: &Spanned<RawController>,
) -> Result<ControllerSpec, CampaignFileError> {
    let r = c.get_ref();
    let design = r.settling_time_s.is_some() || r.overshoot_pct.is_some();
    let gains = r.k1.is_some() || r.k2.is_some() || r.g.is_some() || r.ki.is_some();
    let kind = match &r.kind {
        None => None,
        Some(k) if CONTROLLER_KINDS.contains(&k.get_ref().as_str()) => Some(k),
        Some(k) => {
            return Err(cx.err(
                k.span(),
                format!(
                    "unknown controller kind \"{}\": give \"paper\", \"state-feedback\" or \"integral\"",
                    k.get_ref()
                ),
            ))
        }
    };
    if let Some(k) = kind {
        if gains {
            return Err(cx.err(
                k.span(),
                "a controller kind is designed (or the paper's): give explicit k1, k2, g (and ki) without a kind",
            ));
        }
        if k.get_ref() == "paper" {
            if design {
                return Err(cx.err(
                    k.span(),
                    "kind = \"paper\" flies the paper's printed gains: it takes no settling_time_s or overshoot_pct",
                ));
            }
            return Ok(ControllerSpec::Paper);
        }
    }
    let integral = kind.is_some_and(|k| k.get_ref() == "integral");
    match (design, r.k1, r.k2, r.g) {
        (false, Some(k1), Some(k2), Some(g)) => {
            let ki = r.ki.unwrap_or(0.0);
            if [k1, k2, g, ki].iter().all(|v| v.is_finite()) {
                Ok(ControllerSpec::Gains { k1, k2, g, ki })
            } else {
                Err(cx.err(c.span(), "controller gains must be finite numbers"))
            }
        }
        (true, None, None, None) if r.ki.is_none() => {
            let (ts, os) = match (&r.settling_time_s, &r.overshoot_pct) {
                (Some(t), Some(o)) => (t, o),
                _ => {
                    return Err(cx.err(
                        c.span(),
                        "a controller design needs both settling_time_s and overshoot_pct",
                    ))
                }
            };
            let settling_time_s = positive(cx, Some(ts), "settling_time_s")?.unwrap_or_default();
            let overshoot_pct = *os.get_ref();
            if !(0.0..100.0).contains(&overshoot_pct) {
                return Err(cx.err(
                    os.span(),
                    format!("overshoot_pct {overshoot_pct} must be in 0..100"),
                ));
            }
            Ok(if integral {
                ControllerSpec::Integral {
                    settling_time_s,
                    overshoot_pct,
                }
            } else {
                ControllerSpec::Design {
                    settling_time_s,
                    overshoot_pct,
                }
            })
        }
        (false, None, None, None) if r.ki.is_none() => Ok(match DEFAULT_CONTROLLER {
            ControllerSpec::Design {
                settling_time_s,
                overshoot_pct,
            } if integral => ControllerSpec::Integral {
                settling_time_s,
                overshoot_pct,
            },
            other => other,
        }),
        _ => Err(cx.err(
            c.span(),
            "give the controller either settling_time_s and overshoot_pct, or all of k1, k2 and g (ki optional)",
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Campaign, CampaignFileError> {
        Campaign::parse(text, Path::new("test.toml"))
    }

    fn line_of(text: &str) -> usize {
        parse(text)
            .expect_err("must be refused")
            .line()
            .expect("a line")
    }

    const GRID: &str = r#"
name = "g"
slopes_deg = [-10, 0, 10]
distances_m = [5, 50]
repetitions = 3
"#;

    #[test]
    fn grid_with_defaults() {
        let c = parse(GRID).unwrap();
        assert_eq!(c.name, "g");
        assert_eq!(c.points.len(), 6);
        assert_eq!(c.experiment_count(), 18);
        assert_eq!(c.points[0].slope_deg, -10.0);
        assert_eq!(c.points[1].distance_m, 50.0);
        assert_eq!(c.order, Order::Grid);
        assert_eq!(c.infeasible, Infeasible::Refuse);
        assert_eq!(c.tolerance, DEFAULT_TOLERANCE);
        assert_eq!(c.controller, DEFAULT_CONTROLLER);
        assert_eq!(c.decimation, 1);
        assert_eq!(c.max_attempts, DEFAULT_MAX_ATTEMPTS);
    }

    #[test]
    fn full_file() {
        let c = parse(
            r#"
name = "full"
notes = "new bearing"
robot = "robot.toml"
order = "shuffled"
seed = 7
planner = "compensated"
infeasible = "skip"
tolerance = 0.05
[[experiment]]
slope_deg = 12.5
distance_m = 30
repetitions = 2
[[experiment]]
slope_deg = -5
distance_m = 10
[controller]
k1 = -0.02
k2 = -9.4
g = 0.02
[spin_up]
ramp_rad_s2 = 500
hold_s = 0
settle_tolerance_rad_s = 1
[telemetry]
decimation = 4
[retry]
max_attempts = 3
"#,
        )
        .unwrap();
        assert_eq!(c.points.len(), 2);
        assert_eq!(c.experiment_count(), 3);
        assert_eq!(c.order, Order::Shuffled);
        assert_eq!(c.seed, 7);
        assert_eq!(c.planner, PlannerChoice::Compensated);
        assert_eq!(c.infeasible, Infeasible::Skip);
        assert_eq!(c.tolerance, 0.05);
        assert_eq!(
            c.controller,
            ControllerSpec::Gains {
                k1: -0.02,
                k2: -9.4,
                g: 0.02,
                ki: 0.0
            }
        );
        assert_eq!(c.spin_up.ramp_rad_s2, 500.0);
        assert_eq!(c.spin_up.hold_s, 0.0);
        assert_eq!(c.decimation, 4);
        assert_eq!(c.max_attempts, 3);
        assert_eq!(c.robot, Some(PathBuf::from("robot.toml")));
    }

    #[test]
    fn unknown_key_is_refused_with_its_line() {
        let text = "name = \"x\"\nslopes_deg = [0]\ndistances_m = [5]\nrepetitons = 3\n";
        let err = parse(text).unwrap_err();
        assert_eq!(err.line(), Some(4));
        assert!(err.to_string().contains("repetitons"), "{err}");
        assert!(err.to_string().starts_with("test.toml:4:"), "{err}");
        // Unknown keys inside tables too.
        let text = "name = \"x\"\nslopes_deg = [0]\ndistances_m = [5]\n[spin_up]\nramp = 3\n";
        assert_eq!(line_of(text), 5);
    }

    #[test]
    fn slope_out_of_range_is_refused_with_its_line() {
        let text = "name = \"x\"\ndistances_m = [5]\nslopes_deg = [\n  0,\n  35,\n]\n";
        let err = parse(text).unwrap_err();
        assert_eq!(err.line(), Some(5));
        assert!(err.to_string().contains("35"), "{err}");
        assert!(err.to_string().contains("-30..30"), "{err}");
        let text = "name = \"x\"\n[[experiment]]\nslope_deg = -31\ndistance_m = 5\n";
        assert_eq!(line_of(text), 3);
        // The range is inclusive.
        assert!(parse("name = \"x\"\nslopes_deg = [-30, 30]\ndistances_m = [5]\n").is_ok());
    }

    #[test]
    fn malformed_lists_are_refused_with_their_line() {
        // Unterminated.
        assert_eq!(
            line_of("name = \"x\"\ndistances_m = [5]\nslopes_deg = [0, 5\n"),
            3
        );
        // Wrong element type.
        let err =
            parse("name = \"x\"\nslopes_deg = [0]\ndistances_m = [5, \"ten\"]\n").unwrap_err();
        assert_eq!(err.line(), Some(3));
        // Empty.
        assert_eq!(
            line_of("name = \"x\"\nslopes_deg = []\ndistances_m = [5]\n"),
            2
        );
        // Duplicate.
        assert_eq!(
            line_of("name = \"x\"\nslopes_deg = [0]\ndistances_m = [5,\n5]\n"),
            4
        );
        // Not a list.
        assert_eq!(
            line_of("name = \"x\"\nslopes_deg = 0\ndistances_m = [5]\n"),
            2
        );
        // Non-positive distance.
        assert_eq!(
            line_of("name = \"x\"\nslopes_deg = [0]\ndistances_m = [0]\n"),
            3
        );
    }

    #[test]
    fn inconsistent_files_are_refused() {
        assert!(parse("name = \"x\"\nslopes_deg = [0]\n").is_err());
        assert!(parse("name = \"x\"\n").is_err());
        assert!(parse("slopes_deg = [0]\ndistances_m = [5]\n").is_err());
        let shuffled_without_seed =
            "name = \"x\"\nslopes_deg = [0]\ndistances_m = [5]\norder = \"shuffled\"\n";
        assert!(parse(shuffled_without_seed)
            .unwrap_err()
            .to_string()
            .contains("seed"));
        assert_eq!(
            line_of("name = \"x\"\nslopes_deg = [0]\ndistances_m = [5]\norder = \"random\"\n"),
            4
        );
        assert_eq!(
            line_of("name = \"x\"\nslopes_deg = [0]\ndistances_m = [5]\ntolerance = 10\n"),
            4
        );
        assert_eq!(
            line_of("name = \"x\"\nslopes_deg = [0]\ndistances_m = [5]\nrepetitions = 0\n"),
            4
        );
        assert_eq!(
            line_of("name = \"x\"\nslopes_deg = [0]\ndistances_m = [5]\n[controller]\nk1 = 1\nsettling_time_s = 0.1\n"),
            4
        );
    }

    #[test]
    fn huge_grids_are_refused_by_count_before_any_point_is_made() {
        // 60001 distinct slopes in -30..30, 10000 distances, 10000 repetitions:
        // 6e12 experiments, refused by arithmetic (materialised, the points alone
        // would need 144 TB).
        let slopes: Vec<String> = (0..=60_000)
            .map(|i| format!("{}", i as f64 / 1000.0 - 30.0))
            .collect();
        let distances: Vec<String> = (1..=10_000).map(|d| d.to_string()).collect();
        let text = format!(
            "name = \"huge\"\nslopes_deg = [{}]\ndistances_m = [{}]\nrepetitions = 10000\n",
            slopes.join(", "),
            distances.join(", ")
        );
        let err = parse(&text).unwrap_err();
        let msg = err.to_string();
        assert_eq!(err.line(), Some(2), "{msg}");
        assert!(
            msg.contains("60001 slopes x 10000 distances x 10000 repetitions")
                && msg.contains("more than the 10000 experiments")
                && msg.contains("max_experiments"),
            "{msg}"
        );
        // A grid at the default cap passes; one above it needs max_experiments.
        let grid = |n: usize, extra: &str| {
            let d: Vec<String> = (1..=n).map(|d| d.to_string()).collect();
            format!(
                "name = \"g\"\n{extra}slopes_deg = [0, 10]\ndistances_m = [{}]\nrepetitions = 5\n",
                d.join(",")
            )
        };
        assert_eq!(parse(&grid(1000, "")).unwrap().experiment_count(), 10_000);
        let over = parse(&grid(1001, "")).unwrap_err().to_string();
        assert!(
            over.contains("10010 experiments") || over.contains("x 5 repetitions"),
            "{over}"
        );
        assert_eq!(
            parse(&grid(1001, "max_experiments = 20000\n"))
                .unwrap()
                .experiment_count(),
            10_010
        );
        // The override has a hard ceiling, refused with its line.
        let e = parse(&grid(1, "max_experiments = 100001\n")).unwrap_err();
        assert_eq!(e.line(), Some(2));
        assert!(e.to_string().contains("1..=100000"), "{e}");
        // Explicit lists are counted table by table.
        let mut list = String::from("name = \"l\"\nmax_experiments = 3\n");
        for d in [5, 6] {
            list.push_str(&format!(
                "[[experiment]]\nslope_deg = 0\ndistance_m = {d}\nrepetitions = 2\n"
            ));
        }
        let e = parse(&list).unwrap_err();
        assert_eq!(e.line(), Some(7), "{e}");
        assert!(e.to_string().contains("hold 4 experiments"), "{e}");
    }

    #[test]
    fn duplicates_in_long_lists_are_found_with_their_line() {
        let slopes: Vec<String> = (0..5000)
            .map(|i| format!("{}", i as f64 / 1000.0))
            .collect();
        let text = format!(
            "name = \"d\"\nmax_experiments = 100000\ndistances_m = [5]\nslopes_deg = [\n{},\n2.5]\n",
            slopes.join(",\n")
        );
        let e = parse(&text).unwrap_err();
        assert!(
            e.to_string().contains("slope 2.5 deg is listed twice"),
            "{e}"
        );
        assert_eq!(e.line(), Some(5005));
    }

    #[test]
    fn names_are_plain_file_names() {
        for (name, rule) in [
            ("../../evil", "path separator"),
            ("a/b", "path separator"),
            ("a\\\\b", "path separator"),
            ("..", "'..'"),
            ("x..y", "'..'"),
            (".", "'.'"),
            ("  ", "empty"),
            ("tab\there", "control"),
        ] {
            let text = format!("slopes_deg = [0]\ndistances_m = [5]\nname = \"{name}\"\n");
            let e = parse(&text).unwrap_err();
            assert_eq!(e.line(), Some(3), "{name}: {e}");
            assert!(e.to_string().contains(rule), "{name}: {e}");
        }
        assert!(check_name("quick-2 (new bearing)").is_ok());
    }

    #[test]
    fn controller_kinds() {
        let head = "name = \"x\"\nslopes_deg = [0]\ndistances_m = [5]\n[controller]\n";
        let kind = |body: &str| parse(&format!("{head}{body}"));
        assert_eq!(
            kind("kind = \"paper\"\n").unwrap().controller,
            ControllerSpec::Paper
        );
        assert_eq!(
            kind("kind = \"state-feedback\"\n").unwrap().controller,
            DEFAULT_CONTROLLER
        );
        assert_eq!(
            kind("kind = \"integral\"\nsettling_time_s = 0.2\novershoot_pct = 5\n")
                .unwrap()
                .controller,
            ControllerSpec::Integral {
                settling_time_s: 0.2,
                overshoot_pct: 5.0
            }
        );
        let ControllerSpec::Integral {
            settling_time_s, ..
        } = kind("kind = \"integral\"\n").unwrap().controller
        else {
            panic!("integral by default targets");
        };
        assert_eq!(settling_time_s, 0.1);
        assert_eq!(
            kind("k1 = -0.02\nk2 = -9\ng = 0.02\nki = 0.5\n")
                .unwrap()
                .controller,
            ControllerSpec::Gains {
                k1: -0.02,
                k2: -9.0,
                g: 0.02,
                ki: 0.5
            }
        );
        // Unknown kinds, and kinds with what they do not take, are refused with the line.
        let err = kind("settling_time_s = 0.1\novershoot_pct = 0\nkind = \"pid\"\n").unwrap_err();
        assert_eq!(err.line(), Some(7), "{err}");
        assert!(
            err.to_string().contains("unknown controller kind \"pid\""),
            "{err}"
        );
        let err = kind("kind = \"paper\"\nsettling_time_s = 0.1\novershoot_pct = 0\n").unwrap_err();
        assert_eq!(err.line(), Some(5), "{err}");
        assert!(err.to_string().contains("printed gains"), "{err}");
        let err = kind("kind = \"integral\"\nk1 = 1\nk2 = 1\ng = 1\n").unwrap_err();
        assert_eq!(err.line(), Some(5), "{err}");
        assert!(kind("ki = 0.5\n").is_err());
    }

    #[test]
    fn line_col_counts_from_one() {
        assert_eq!(line_col("ab\ncd", 0), (1, 1));
        assert_eq!(line_col("ab\ncd", 4), (2, 2));
        assert_eq!(line_col("ab\ncd", 99), (2, 3));
    }

    #[test]
    fn shipped_campaigns_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("campaigns");
        let paper = Campaign::load(&dir.join("paper.toml")).unwrap();
        assert_eq!(paper.points.len(), 13 * 6);
        assert_eq!(paper.experiment_count(), 1092);
        assert_eq!(paper.infeasible, Infeasible::Skip);
        let quick = Campaign::load(&dir.join("quick.toml")).unwrap();
        assert!(quick.experiment_count() <= 8);
        assert_eq!(quick.decimation, 1);
        let integral = Campaign::load(&dir.join("paper-integral.toml")).unwrap();
        assert_eq!(integral.points, paper.points);
        assert_eq!(integral.planner, PlannerChoice::Compensated);
        assert_eq!(integral.controller.kind_name(), "integral");
        for kind in CONTROLLER_KINDS {
            let path = dir.join("controllers").join(format!("{kind}.toml"));
            let c = Campaign::load(&path).unwrap();
            assert_eq!(c.controller.kind_name(), kind, "{}", path.display());
            let grid = |c: &Campaign| -> Vec<(f64, f64)> {
                c.points
                    .iter()
                    .map(|p| (p.slope_deg, p.distance_m))
                    .collect()
            };
            assert_eq!(grid(&c), grid(&paper));
            assert_eq!(c.planner, PlannerChoice::Compensated);
        }
    }
}
