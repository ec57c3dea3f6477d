//! What is left to fly: the first attempts not yet journaled, in plan order, then
//! the retries of invalid experiments, which come only after every first attempt.
use super::journal::AttemptVerdict;
use super::plan::ResolvedPlan;
use super::tally::Tally;

/// One attempt to fly.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Task {
    /// Index into the plan's experiments.
    pub experiment: usize,
    /// Attempt number, from 1.
    pub attempt: u32,
}

pub use super::run_folder::recording_name;

/// Experiments of the plan that have no journaled attempt, in flying order.
pub fn first_attempts(plan: &ResolvedPlan, tally: &Tally) -> Vec<Task> {
    (0..plan.experiments.len())
        .filter(|&experiment| tally.latest(experiment).is_none())
        .map(|experiment| Task {
            experiment,
            attempt: 1,
        })
        .collect()
}

/// Retries due: experiments whose latest attempt is invalid and that have attempts
/// left under `max_attempts`, in flying order. Empty while any first attempt is
/// still missing (retries run at the end of the campaign).
pub fn retries(plan: &ResolvedPlan, tally: &Tally, max_attempts: u32) -> Vec<Task> {
    if !first_attempts(plan, tally).is_empty() {
        return Vec::new();
    }
    (0..plan.experiments.len())
        .filter_map(|experiment| {
            let (attempt, verdict) = tally.latest(experiment)?;
            (verdict == AttemptVerdict::Invalid && attempt < max_attempts).then_some(Task {
                experiment,
                attempt: attempt + 1,
            })
        })
        .collect()
}

/// Everything left: first attempts if any are missing, else the retries due.
pub fn next_round(plan: &ResolvedPlan, tally: &Tally, max_attempts: u32) -> Vec<Task> {
    let first = first_attempts(plan, tally);
    if first.is_empty() {
        retries(plan, tally, max_attempts)
    } else {
        first
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::campaign::file::Campaign;
    use crate::campaign::journal::JournalEntry;
    use hopbench_model::params::Params;
    use hopbench_recording::Outcome;
    use std::path::Path;

    fn plan() -> ResolvedPlan {
        let c = Campaign::parse(
            "name = \"s\"\nslopes_deg = [0]\ndistances_m = [10, 30]\nrepetitions = 2\n",
            Path::new("t.toml"),
        )
        .unwrap();
        ResolvedPlan::resolve(&c, &Params::default_paper()).unwrap()
    }

    fn entry(id: &str, attempt: u32, verdict: AttemptVerdict) -> JournalEntry {
        JournalEntry {
            id: id.into(),
            attempt,
            file: recording_name(id, attempt),
            sha256: String::new(),
            outcome: Outcome::Completed,
            verdict,
            reason: None,
            settle_timeout: None,
        }
    }

    #[test]
    fn names() {
        assert_eq!(recording_name("x", 1), "x.mcap");
        assert_eq!(recording_name("x", 3), "x.a3.mcap");
    }

    #[test]
    fn resume_starts_at_the_first_unfinished_and_retries_come_last() {
        let p = plan();
        let ids: Vec<&str> = p.experiments.iter().map(|e| e.id.as_str()).collect();
        assert_eq!(next_round(&p, &Tally::new(4), 2).len(), 4);
        let done = vec![
            entry(ids[0], 1, AttemptVerdict::Invalid),
            entry(ids[2], 1, AttemptVerdict::Pass),
        ];
        let round = next_round(&p, &Tally::from_entries(&p, &done), 2);
        assert_eq!(
            round,
            [
                Task {
                    experiment: 1,
                    attempt: 1
                },
                Task {
                    experiment: 3,
                    attempt: 1
                }
            ]
        );
        assert!(
            retries(&p, &Tally::from_entries(&p, &done), 2).is_empty(),
            "retries wait for the end"
        );
        let mut all = done.clone();
        all.push(entry(ids[1], 1, AttemptVerdict::Fail));
        all.push(entry(ids[3], 1, AttemptVerdict::Invalid));
        let round = next_round(&p, &Tally::from_entries(&p, &all), 3);
        assert_eq!(
            round,
            [
                Task {
                    experiment: 0,
                    attempt: 2
                },
                Task {
                    experiment: 3,
                    attempt: 2
                }
            ]
        );
        // The limit counts every attempt.
        all.push(entry(ids[0], 2, AttemptVerdict::Invalid));
        all.push(entry(ids[3], 2, AttemptVerdict::Marginal));
        assert_eq!(
            next_round(&p, &Tally::from_entries(&p, &all), 3),
            [Task {
                experiment: 0,
                attempt: 3
            }]
        );
        all.push(entry(ids[0], 3, AttemptVerdict::Invalid));
        assert!(next_round(&p, &Tally::from_entries(&p, &all), 3).is_empty());
        assert!(
            next_round(&p, &Tally::from_entries(&p, &all[..4]), 1).is_empty(),
            "max_attempts 1 never retries"
        );
    }
}
