//! The self-test's report: one [`Check`] per step, each passed, failed (with the
//! likely cause and the fix) or skipped (with why), printed as text or JSON.
use std::fmt;

use serde::Serialize;

/// The outcome of one check.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// The check passed.
    Pass,
    /// The check failed; its cause and fix say why and what to do.
    Fail,
    /// The check did not run; its detail says why.
    Skipped,
}

impl Status {
    /// The word printed for it.
    pub fn word(self) -> &'static str {
        match self {
            Status::Pass => "pass",
            Status::Fail => "fail",
            Status::Skipped => "skipped",
        }
    }
}

/// One check of the self-test.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Check {
    /// The check's name (snake case, one of [`super::CHECKS`]).
    pub name: &'static str,
    /// Pass, fail or skipped.
    pub status: Status,
    /// What was measured, or why the check was skipped.
    pub detail: String,
    /// The likely cause of a failure.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cause: Option<String>,
    /// What to do about a failure.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fix: Option<String>,
}

impl Check {
    /// A passed check with what was measured.
    pub fn pass(name: &'static str, detail: impl Into<String>) -> Check {
        Check {
            name,
            status: Status::Pass,
            detail: detail.into(),
            cause: None,
            fix: None,
        }
    }

    /// A failed check: what was measured, the likely cause and the fix.
    pub fn fail(
        name: &'static str,
        detail: impl Into<String>,
        cause: impl Into<String>,
        fix: impl Into<String>,
    ) -> Check {
        Check {
            name,
            status: Status::Fail,
            detail: detail.into(),
            cause: Some(cause.into()),
            fix: Some(fix.into()),
        }
    }

    /// A check that did not run, and why.
    pub fn skipped(name: &'static str, why: impl Into<String>) -> Check {
        Check {
            name,
            status: Status::Skipped,
            detail: why.into(),
            cause: None,
            fix: None,
        }
    }
}

/// Every check of one self-test, in the order they ran (or would have).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// Whether every check passed.
    pub passed: bool,
    /// The checks.
    pub checks: Vec<Check>,
}

impl Report {
    /// A report of `checks`, those of [`super::CHECKS`] missing from it skipped with
    /// `why` (the sequence stopped before them).
    pub fn new(mut checks: Vec<Check>, why: &str) -> Report {
        for name in super::CHECKS {
            if !checks.iter().any(|c| c.name == name) {
                checks.push(Check::skipped(name, why));
            }
        }
        let passed = checks.iter().all(|c| c.status == Status::Pass);
        Report { passed, checks }
    }

    /// The check named `name`, if the report has it.
    pub fn check(&self, name: &str) -> Option<&Check> {
        self.checks.iter().find(|c| c.name == name)
    }

    /// The first failed check, if any.
    pub fn first_failure(&self) -> Option<&Check> {
        self.checks.iter().find(|c| c.status == Status::Fail)
    }
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let width = self.checks.iter().map(|c| c.name.len()).max().unwrap_or(0);
        for c in &self.checks {
            writeln!(
                f,
                "{:<7}  {:<width$}  {}",
                c.status.word(),
                c.name,
                c.detail
            )?;
            if let Some(cause) = &c.cause {
                writeln!(f, "{:<7}  {:<width$}  cause: {cause}", "", "")?;
            }
            if let Some(fix) = &c.fix {
                writeln!(f, "{:<7}  {:<width$}  fix: {fix}", "", "")?;
            }
        }
        let count = |s: Status| self.checks.iter().filter(|c| c.status == s).count();
        write!(
            f,
            "{}: {} passed, {} failed, {} skipped",
            if self.passed {
                "self-test passed"
            } else {
                "self-test FAILED"
            },
            count(Status::Pass),
            count(Status::Fail),
            count(Status::Skipped)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_checks_are_skipped_with_the_reason_and_fail_the_report() {
        let r = Report::new(
            vec![
                Check::pass("handshake", "protocol 3"),
                Check::fail("fingerprint", "0x1 vs 0x2", "another build", "reflash"),
            ],
            "the link failed",
        );
        assert!(!r.passed);
        assert_eq!(r.checks.len(), super::super::CHECKS.len());
        let skipped = r.check("direction").unwrap();
        assert_eq!(skipped.status, Status::Skipped);
        assert_eq!(skipped.detail, "the link failed");
        assert_eq!(r.first_failure().unwrap().name, "fingerprint");
        let text = r.to_string();
        assert!(text.contains("cause: another build"), "{text}");
        assert!(text.contains("fix: reflash"), "{text}");
        assert!(text.ends_with("1 passed, 1 failed, 10 skipped"), "{text}");
        let json = serde_json::to_value(&r).unwrap();
        assert_eq!(json["checks"][1]["status"], "fail");
        assert_eq!(json["checks"][0].get("cause"), None);
    }
}
