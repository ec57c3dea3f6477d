//! Brake campaigns and traverses: a campaign file is planned into an ordered list of
//! experiments, flown through a device session, recorded one file per experiment,
//! journaled so an interrupted run resumes where it stopped, and scored by the replay.
pub mod file;
pub mod flight;
pub mod journal;
pub mod line_log;
pub mod plan;
pub mod progress;
pub mod run_folder;
pub mod runner;
pub mod schedule;
pub mod tally;
pub mod traverse;

pub use file::{Campaign, CampaignFileError};
pub use journal::{Journal, JournalEntry, JournalError, RunKind};
pub use plan::{PlannedExperiment, ResolvedPlan, SkippedPoint};
pub use progress::{Progress, Step};
pub use run_folder::RunFolderError;
