//! The persistent job queue: every job the daemon was given, stored in the data folder.
//!
//! The whole queue is one JSON file, `queue.json`, rewritten atomically on every change
//! (written to `queue.json.tmp`, fsynced, renamed over the old file, folder fsynced),
//! so a crash at any moment leaves either the old or the new queue, never a torn one.
//! A job that was running when the daemon died is still `running` in the file; the
//! restarted daemon runs it first, resuming it through its campaign journal.

use std::fs::{self, File, OpenOptions};
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use super::api::{JobInfo, JobSpec, JobState, Progress};

/// File name of the queue inside the data folder.
pub const QUEUE_FILE: &str = "queue.json";
/// Folder (inside the data folder) holding one sub-folder per job.
pub const JOBS_DIR: &str = "jobs";

/// Errors of the queue.
#[derive(Debug, thiserror::Error)]
pub enum QueueError {
    /// Reading or writing the queue file failed.
    #[error("queue file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The queue file is not a queue (hand-edited or from another program).
    #[error("queue file {path} is not a hopbench queue: {source}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What did not parse, with line and column.
        source: serde_json::Error,
    },
    /// No job has that id.
    #[error("no job {0} in the queue")]
    NoSuchJob(u64),
    /// The job already ended.
    #[error("job {id} already ended ({state:?})")]
    Finished {
        /// Job id.
        id: u64,
        /// Its final state.
        state: JobState,
    },
}

/// What is stored in `queue.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
struct Stored {
    /// Id of the next job.
    next_id: u64,
    /// Whether the queue was paused.
    paused: bool,
    /// Every job, oldest first.
    jobs: Vec<JobInfo>,
}

/// The job queue, backed by its file.
#[derive(Debug)]
pub struct Queue {
    path: PathBuf,
    jobs_dir: PathBuf,
    stored: Stored,
}

/// Seconds since the Unix epoch, now.
pub fn unix_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

impl Queue {
    /// Opens the queue in `data_dir`, creating an empty one if there is none.
    pub fn open(data_dir: &Path) -> Result<Self, QueueError> {
        let path = data_dir.join(QUEUE_FILE);
        let jobs_dir = data_dir.join(JOBS_DIR);
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| QueueError::Io { path, source }
        };
        fs::create_dir_all(&jobs_dir).map_err(io(&jobs_dir))?;
        let stored = match fs::read_to_string(&path) {
            Ok(text) => serde_json::from_str(&text).map_err(|source| QueueError::Corrupt {
                path: path.clone(),
                source,
            })?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Stored {
                next_id: 1,
                ..Stored::default()
            },
            Err(e) => return Err(io(&path)(e)),
        };
        Ok(Self {
            path,
            jobs_dir,
            stored,
        })
    }

    /// Writes the queue atomically: tmp file, fsync, rename, fsync of the folder.
    pub fn save(&self) -> Result<(), QueueError> {
        let tmp = self.path.with_extension("json.tmp");
        let io = |p: &Path| {
            let path = p.to_path_buf();
            move |source| QueueError::Io { path, source }
        };
        {
            // Streamed to the file, so that saving a long queue needs no copy of it
            // in memory.
            let f = File::create(&tmp).map_err(io(&tmp))?;
            let mut w = BufWriter::new(f);
            serde_json::to_writer_pretty(&mut w, &self.stored).map_err(|e| QueueError::Io {
                path: tmp.clone(),
                source: e.into(),
            })?;
            let f = w.into_inner().map_err(|e| io(&tmp)(e.into_error()))?;
            f.sync_all().map_err(io(&tmp))?;
        }
        fs::rename(&tmp, &self.path).map_err(io(&self.path))?;
        if let Some(dir) = self.path.parent() {
            // Makes the rename itself durable.
            OpenOptions::new()
                .read(true)
                .open(dir)
                .and_then(|d| d.sync_all())
                .map_err(io(dir))?;
        }
        Ok(())
    }

    /// Every job, oldest first.
    pub fn jobs(&self) -> &[JobInfo] {
        &self.stored.jobs
    }

    /// The job with this id.
    pub fn get(&self, id: u64) -> Option<&JobInfo> {
        self.stored.jobs.iter().find(|j| j.id == id)
    }

    /// Whether the queue is paused.
    pub fn paused(&self) -> bool {
        self.stored.paused
    }

    /// Pauses or resumes the queue and saves it.
    pub fn set_paused(&mut self, paused: bool) -> Result<(), QueueError> {
        self.stored.paused = paused;
        self.save()
    }

    /// Jobs waiting to start.
    pub fn queued(&self) -> u64 {
        self.stored
            .jobs
            .iter()
            .filter(|j| j.state == JobState::Queued)
            .count() as u64
    }

    /// Whether [`Queue::start_next`] would start a job.
    pub fn has_work(&self) -> bool {
        !self.stored.paused
            && self
                .stored
                .jobs
                .iter()
                .any(|j| matches!(j.state, JobState::Queued | JobState::Running))
    }

    /// The running job, if any.
    pub fn running(&self) -> Option<&JobInfo> {
        self.stored
            .jobs
            .iter()
            .find(|j| j.state == JobState::Running)
    }

    /// Appends a job and saves the queue; its output folder is `jobs/<id>`.
    pub fn submit(&mut self, spec: JobSpec) -> Result<JobInfo, QueueError> {
        let id = self.stored.next_id.max(1);
        self.stored.next_id = id + 1;
        let job = JobInfo {
            id,
            spec,
            state: JobState::Queued,
            progress: Progress::default(),
            submitted_unix_s: unix_now(),
            started_unix_s: None,
            finished_unix_s: None,
            resumes: 0,
            out_dir: self.jobs_dir.join(id.to_string()),
            error: None,
            result: None,
        };
        self.stored.jobs.push(job.clone());
        self.save()?;
        Ok(job)
    }

    /// The job to run next unless paused: the one interrupted while running (resumed
    /// through its journal), else the oldest queued one. Marks it running and saves.
    /// Returns the job and whether it is a resumption.
    pub fn start_next(&mut self) -> Result<Option<(JobInfo, bool)>, QueueError> {
        if self.stored.paused {
            return Ok(None);
        }
        let (idx, resume) = match self
            .stored
            .jobs
            .iter()
            .position(|j| j.state == JobState::Running)
        {
            Some(i) => (i, true),
            None => match self
                .stored
                .jobs
                .iter()
                .position(|j| j.state == JobState::Queued)
            {
                Some(i) => (i, false),
                None => return Ok(None),
            },
        };
        let job = &mut self.stored.jobs[idx];
        job.state = JobState::Running;
        if resume {
            job.resumes += 1;
        }
        job.started_unix_s.get_or_insert_with(unix_now);
        let job = job.clone();
        self.save()?;
        Ok(Some((job, resume)))
    }

    /// Records a running job's progress (kept in memory; saved with the next change,
    /// since the journal, not the queue, is what a resume relies on).
    pub fn set_progress(&mut self, id: u64, progress: Progress) -> Option<JobInfo> {
        let job = self.stored.jobs.iter_mut().find(|j| j.id == id)?;
        job.progress = progress;
        Some(job.clone())
    }

    /// Ends a job with a final state, an optional error and result, and saves.
    pub fn finish(
        &mut self,
        id: u64,
        state: JobState,
        error: Option<String>,
        result: Option<serde_json::Value>,
    ) -> Result<JobInfo, QueueError> {
        let job = self
            .stored
            .jobs
            .iter_mut()
            .find(|j| j.id == id)
            .ok_or(QueueError::NoSuchJob(id))?;
        job.state = state;
        job.error = error;
        job.result = result;
        job.finished_unix_s = Some(unix_now());
        let job = job.clone();
        self.save()?;
        Ok(job)
    }

    /// Ends as failed every job that has not ended and that `refuse` finds a reason
    /// against (the daemon's start-up runs the job checks on a stored queue), with
    /// that reason, and saves; returns their ids. A job that could no longer run is
    /// so settled once, never started into a crash loop.
    pub fn fail_refused(
        &mut self,
        refuse: impl Fn(&JobSpec) -> Option<String>,
    ) -> Result<Vec<u64>, QueueError> {
        let now = unix_now();
        let mut failed = Vec::new();
        for job in self.stored.jobs.iter_mut().filter(|j| !j.state.is_final()) {
            if let Some(why) = refuse(&job.spec) {
                job.state = JobState::Failed;
                job.error = Some(format!("refused at start-up: {why}"));
                job.finished_unix_s = Some(now);
                failed.push(job.id);
            }
        }
        if !failed.is_empty() {
            self.save()?;
        }
        Ok(failed)
    }

    /// Marks a job cancelled, if it has not ended, and saves. The caller stops the
    /// device first when the job was running.
    pub fn cancel(&mut self, id: u64) -> Result<JobInfo, QueueError> {
        let job = self
            .stored
            .jobs
            .iter()
            .find(|j| j.id == id)
            .ok_or(QueueError::NoSuchJob(id))?;
        if job.state.is_final() {
            return Err(QueueError::Finished {
                id,
                state: job.state,
            });
        }
        self.finish(
            id,
            JobState::Cancelled,
            Some("cancelled by a client".into()),
            None,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brake() -> JobSpec {
        JobSpec::Brake {
            omega_rad_s: Some(200.0),
            brake_time_s: Some(0.1),
            slope_deg: None,
            distance_m: None,
            controller: None,
        }
    }

    #[test]
    fn jobs_survive_a_reopen_and_the_running_one_is_resumed_first() {
        let dir = tempfile::tempdir().unwrap();
        let mut q = Queue::open(dir.path()).unwrap();
        let a = q.submit(brake()).unwrap();
        let b = q.submit(brake()).unwrap();
        assert_eq!((a.id, b.id), (1, 2));
        assert_eq!(a.out_dir, dir.path().join("jobs/1"));
        let (started, resumed) = q.start_next().unwrap().unwrap();
        assert_eq!((started.id, resumed), (1, false));
        drop(q); // as if killed: job 1 is still "running" on disk
        let mut q = Queue::open(dir.path()).unwrap();
        assert_eq!(q.running().unwrap().id, 1);
        let (again, resumed) = q.start_next().unwrap().unwrap();
        assert_eq!((again.id, resumed, again.resumes), (1, true, 1));
        q.finish(1, JobState::Done, None, None).unwrap();
        let (next, resumed) = q.start_next().unwrap().unwrap();
        assert_eq!((next.id, resumed), (2, false));
        // Ids keep increasing across reopen.
        let mut q = Queue::open(dir.path()).unwrap();
        assert_eq!(q.submit(brake()).unwrap().id, 3);
    }

    #[test]
    fn a_paused_queue_starts_nothing_and_stays_paused() {
        let dir = tempfile::tempdir().unwrap();
        let mut q = Queue::open(dir.path()).unwrap();
        q.submit(brake()).unwrap();
        q.set_paused(true).unwrap();
        assert!(!q.has_work());
        assert!(q.start_next().unwrap().is_none());
        let mut q = Queue::open(dir.path()).unwrap();
        assert!(q.paused());
        q.set_paused(false).unwrap();
        assert!(q.has_work());
        assert!(q.start_next().unwrap().is_some());
    }

    #[test]
    fn cancel_refuses_unknown_and_finished_jobs() {
        let dir = tempfile::tempdir().unwrap();
        let mut q = Queue::open(dir.path()).unwrap();
        let a = q.submit(brake()).unwrap();
        assert!(matches!(q.cancel(9), Err(QueueError::NoSuchJob(9))));
        let c = q.cancel(a.id).unwrap();
        assert_eq!(c.state, JobState::Cancelled);
        assert!(matches!(
            q.cancel(a.id),
            Err(QueueError::Finished {
                state: JobState::Cancelled,
                ..
            })
        ));
        assert!(q.start_next().unwrap().is_none());
    }

    #[test]
    fn the_save_is_atomic_and_leaves_no_temporary_file() {
        use std::io::Read;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(QUEUE_FILE);
        let mut q = Queue::open(dir.path()).unwrap();
        q.submit(brake()).unwrap();
        let before = fs::read_to_string(&path).unwrap();
        // A reader that opened the file before a save reads the old queue whole:
        // the save replaces the file, it never rewrites it in place.
        let mut reader = File::open(&path).unwrap();
        q.submit(brake()).unwrap();
        let mut seen = String::new();
        reader.read_to_string(&mut seen).unwrap();
        assert_eq!(seen, before);
        let after: serde_json::Value =
            serde_json::from_str(&fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(after["jobs"].as_array().unwrap().len(), 2);
        assert!(!dir.path().join("queue.json.tmp").exists());

        // A save that cannot write its temporary file fails and leaves the last
        // complete queue in place (a folder squats the temporary name).
        fs::create_dir(dir.path().join("queue.json.tmp")).unwrap();
        let saved = fs::read_to_string(&path).unwrap();
        assert!(q.submit(brake()).is_err());
        assert_eq!(fs::read_to_string(&path).unwrap(), saved);
        fs::remove_dir(dir.path().join("queue.json.tmp")).unwrap();

        // A stale temporary file from a crash mid-write does not matter.
        fs::write(dir.path().join("queue.json.tmp"), "{torn").unwrap();
        let q = Queue::open(dir.path()).unwrap();
        assert_eq!(q.jobs().len(), 2);
    }

    #[test]
    fn jobs_refused_at_start_up_fail_once_and_are_never_started() {
        let dir = tempfile::tempdir().unwrap();
        let mut q = Queue::open(dir.path()).unwrap();
        let bad = JobSpec::Brake {
            omega_rad_s: Some(1e9),
            brake_time_s: Some(0.1),
            slope_deg: None,
            distance_m: None,
            controller: None,
        };
        let a = q.submit(bad.clone()).unwrap();
        let b = q.submit(brake()).unwrap();
        let c = q.submit(bad.clone()).unwrap();
        q.finish(c.id, JobState::Done, None, None).unwrap();
        q.start_next().unwrap(); // a is running when the daemon dies
        drop(q);
        let mut q = Queue::open(dir.path()).unwrap();
        let refuse = |s: &JobSpec| (*s == bad).then(|| "omega too high".to_string());
        assert_eq!(q.fail_refused(refuse).unwrap(), vec![a.id]);
        let failed = q.get(a.id).unwrap();
        assert_eq!(failed.state, JobState::Failed);
        assert_eq!(
            failed.error.as_deref(),
            Some("refused at start-up: omega too high")
        );
        // Finished jobs are left alone; the next job to start is the good one.
        assert_eq!(q.get(c.id).unwrap().state, JobState::Done);
        let (next, resumed) = q.start_next().unwrap().unwrap();
        assert_eq!((next.id, resumed), (b.id, false));
        // Stored: a reopened queue has it failed too.
        let q = Queue::open(dir.path()).unwrap();
        assert_eq!(q.get(a.id).unwrap().state, JobState::Failed);
    }

    #[test]
    fn a_corrupt_queue_file_is_refused_with_its_position() {
        let dir = tempfile::tempdir().unwrap();
        fs::write(dir.path().join(QUEUE_FILE), "{\n \"next_id\": \"x\"}").unwrap();
        let e = Queue::open(dir.path()).unwrap_err().to_string();
        assert!(e.contains("queue.json") && e.contains("line 2"), "{e}");
    }
}
