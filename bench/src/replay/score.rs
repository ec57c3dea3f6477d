//! Scoring a landing against its target.
use serde::{Deserialize, Serialize};

/// Width of the marginal band, as a fraction of the target: a landing within the
/// tolerance but by less than this is `marginal`.
pub const MARGIN: f64 = 0.01;

/// An experiment's verdict.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Within the tolerance by at least [`MARGIN`] of the target.
    Pass,
    /// Within the tolerance by less than [`MARGIN`] of the target (counts as a pass).
    Marginal,
    /// Outside the tolerance.
    Fail,
    /// Not scored: the response could not be measured (gap, abort, cut recording).
    Invalid,
}

impl Verdict {
    /// The verdict's name as in the reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Pass => "pass",
            Verdict::Marginal => "marginal",
            Verdict::Fail => "fail",
            Verdict::Invalid => "invalid",
        }
    }

    /// Pass or marginal.
    pub fn is_pass(self) -> bool {
        matches!(self, Verdict::Pass | Verdict::Marginal)
    }
}

/// The relative error |d - target| / target.
pub fn relative_error(distance_m: f64, target_m: f64) -> f64 {
    (distance_m - target_m).abs() / target_m
}

/// Scores `distance_m` against `target_m` with `tolerance` (a fraction, 0.10 = 10 %).
/// Returns the relative error and the verdict; a non-finite distance is invalid.
pub fn score(distance_m: f64, target_m: f64, tolerance: f64) -> (f64, Verdict) {
    if !distance_m.is_finite() || target_m.is_nan() || target_m <= 0.0 {
        return (f64::NAN, Verdict::Invalid);
    }
    let e = relative_error(distance_m, target_m);
    let verdict = if e > tolerance {
        Verdict::Fail
    } else if e > tolerance - MARGIN {
        Verdict::Marginal
    } else {
        Verdict::Pass
    };
    (e, verdict)
}
