//! The one progress path of campaigns and traverses: the runner and the traverse call
//! the caller's function once at the start and again after every journaled attempt
//! or hop, on the thread that called them. The command line draws its progress bar
//! and prints its hop lines from it; the daemon updates the job's progress from it.
use super::journal::JournalEntry;
use super::tally::Tally;
use super::traverse::HopResult;

/// How far a campaign or a traverse is.
#[derive(Debug, Clone, Copy)]
pub struct Progress<'a> {
    /// Attempts (campaign) or hops (traverse) done, those journaled by an earlier run
    /// included.
    pub done: u64,
    /// Expected in all, as known now: a campaign's planned experiments and every
    /// retry scheduled so far; a traverse's hops done and those its plan still holds
    /// (within its hop limit).
    pub total: u64,
    /// What just finished; `None` for the report at the start.
    pub step: Option<Step<'a>>,
}

/// What finished.
#[derive(Debug, Clone, Copy)]
pub enum Step<'a> {
    /// A campaign attempt was journaled; `tally` counts every attempt so far, this
    /// one included.
    Attempt {
        /// The attempt just journaled.
        entry: &'a JournalEntry,
        /// The latest attempt of each experiment and the counts, earlier runs
        /// included.
        tally: &'a Tally,
    },
    /// A traverse hop landed (or was recovered from the journal on a resume).
    Hop(&'a HopResult),
}
