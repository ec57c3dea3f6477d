//! What a campaign keeps of its journal in memory: per planned experiment, its
//! latest attempt number and verdict, and running counts. The attempts themselves
//! stay in the journal on disk ([`super::journal`]); what is listed from them
//! (retries, experiments still invalid, every attempt for `--json`) is read from it
//! streaming, so a campaign's memory does not grow with the attempts it flies.
use std::collections::HashMap;

use super::journal::{AttemptVerdict, Journal, JournalEntry, JournalError};
use super::plan::ResolvedPlan;

/// The latest attempt of every planned experiment and the counts over them.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Tally {
    /// By plan index: the latest attempt and its verdict, `None` before the first.
    latest: Vec<Option<(u32, AttemptVerdict)>>,
    /// Attempts journaled, earlier runs included.
    attempts: u64,
    /// Experiments with at least one attempt.
    experiments: u64,
    /// Latest attempts by verdict: pass, marginal, fail, invalid.
    verdicts: [u64; 4],
}

fn slot(v: AttemptVerdict) -> usize {
    match v {
        AttemptVerdict::Pass => 0,
        AttemptVerdict::Marginal => 1,
        AttemptVerdict::Fail => 2,
        AttemptVerdict::Invalid => 3,
    }
}

impl Tally {
    /// No attempt yet for a plan of `experiments` experiments.
    pub fn new(experiments: usize) -> Self {
        Tally {
            latest: vec![None; experiments],
            ..Tally::default()
        }
    }

    /// The tally of `entries` (a journal's) against `plan`; entries whose id is not
    /// in the plan count as attempts only.
    pub fn from_entries<'a>(
        plan: &ResolvedPlan,
        entries: impl IntoIterator<Item = &'a JournalEntry>,
    ) -> Self {
        let mut tally = Tally::new(plan.experiments.len());
        let index = PlanIndex::new(plan);
        for e in entries {
            tally.record(index.get(&e.id), e.attempt, e.verdict);
        }
        tally
    }

    /// Counts one journaled attempt of the planned experiment `experiment` (`None`:
    /// not in the plan, counted as an attempt only). The latest attempt is the one
    /// with the highest number (the first of equal ones).
    pub fn record(&mut self, experiment: Option<usize>, attempt: u32, verdict: AttemptVerdict) {
        self.attempts += 1;
        let Some(l) = experiment.and_then(|i| self.latest.get_mut(i)) else {
            return;
        };
        match *l {
            Some((a, _)) if a >= attempt => {}
            Some((_, old)) => {
                self.verdicts[slot(old)] -= 1;
                self.verdicts[slot(verdict)] += 1;
                *l = Some((attempt, verdict));
            }
            None => {
                self.experiments += 1;
                self.verdicts[slot(verdict)] += 1;
                *l = Some((attempt, verdict));
            }
        }
    }

    /// The latest attempt of planned experiment `experiment` and its verdict.
    pub fn latest(&self, experiment: usize) -> Option<(u32, AttemptVerdict)> {
        self.latest.get(experiment).copied().flatten()
    }

    /// Attempts journaled, earlier runs included.
    pub fn attempts(&self) -> u64 {
        self.attempts
    }

    /// Planned experiments with at least one attempt.
    pub fn experiments(&self) -> u64 {
        self.experiments
    }

    /// Experiments whose latest attempt got `verdict`.
    pub fn count(&self, verdict: AttemptVerdict) -> u64 {
        self.verdicts[slot(verdict)]
    }
}

/// Plan index by experiment id, borrowing the plan's ids.
pub struct PlanIndex<'a>(HashMap<&'a str, usize>);

impl<'a> PlanIndex<'a> {
    /// The index of `plan`.
    pub fn new(plan: &'a ResolvedPlan) -> Self {
        PlanIndex(
            plan.experiments
                .iter()
                .enumerate()
                .map(|(i, e)| (e.id.as_str(), i))
                .collect(),
        )
    }

    /// The plan index of experiment `id`.
    pub fn get(&self, id: &str) -> Option<usize> {
        self.0.get(id).copied()
    }
}

/// The invalid attempts of a journal that were retried (another attempt of the same
/// experiment follows), in journal order, and each experiment whose latest attempt
/// is still invalid (its latest entry), in the order the experiments first appear.
/// Read from the journal at `path` in two streaming passes; only invalid attempts
/// are held.
pub fn retried_and_still_invalid(
    path: &std::path::Path,
) -> Result<(Vec<JournalEntry>, Vec<JournalEntry>), JournalError> {
    let mut invalid = Vec::new();
    Journal::read_with(path, |e| {
        if e.verdict == AttemptVerdict::Invalid {
            invalid.push(e)
        }
    })?;
    if invalid.is_empty() {
        return Ok((Vec::new(), Vec::new()));
    }
    // For each id with an invalid attempt: where it first appears, and its attempts.
    let mut seen: HashMap<String, (usize, Vec<u32>)> = invalid
        .iter()
        .map(|e| (e.id.clone(), (usize::MAX, Vec::new())))
        .collect();
    let mut position = 0;
    Journal::read_with(path, |e| {
        if let Some((first, attempts)) = seen.get_mut(&e.id) {
            *first = (*first).min(position);
            attempts.push(e.attempt);
        }
        position += 1;
    })?;
    let retried = invalid
        .iter()
        .filter(|e| seen[&e.id].1.contains(&(e.attempt + 1)))
        .cloned()
        .collect();
    let mut still: Vec<(usize, JournalEntry)> = Vec::new();
    let mut listed = std::collections::HashSet::new();
    for e in invalid {
        let (first, attempts) = &seen[&e.id];
        let latest = attempts.iter().copied().max().unwrap_or(0);
        // The first entry of the latest attempt number, as the tally counts it.
        if e.attempt == latest && listed.insert(e.id.clone()) {
            still.push((*first, e));
        }
    }
    still.sort_by_key(|(first, _)| *first);
    Ok((retried, still.into_iter().map(|(_, e)| e).collect()))
}
