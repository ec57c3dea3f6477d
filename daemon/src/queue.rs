//! The persistent job queue: every job the daemon was given, stored in the data folder.
//!
//! The queue is an append-only log, `queue.jsonl`: one JSON record a line, each
//! either a job as it now stands (the job with that id replaced) or the paused flag.
//! A change appends one record and syncs it to disk before it is acknowledged, so a
//! submit costs the same whatever the queue's length. When the log holds more
//! records than the queue has jobs (and at least [`COMPACT_AFTER`]) it is compacted:
//! the queue as it stands written to `queue.jsonl.tmp`, fsynced, renamed over the log
//! and the folder fsynced, so a crash at any moment leaves the old log or the new
//! one, never a torn one.
//!
//! A crash in the middle of an append can leave a torn last line: it is detected
//! when the log is opened, cut off and reported ([`Queue::torn_bytes`]): it was
//! never acknowledged. A damaged line anywhere else is refused, since skipping it
//! would lose a change. A queue stored whole as `queue.json` by earlier versions is
//! read once and carried into the log.
//!
//! A job that was running when the daemon died is still `running` in the log; the
//! restarted daemon runs it first, resuming it through its campaign journal.

use std::fs::{self, File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use super::api::{JobInfo, JobSpec, JobState, Progress};
use hopbench_bench::campaign::line_log::read_lines;

/// File name of the queue's log inside the data folder.
pub const QUEUE_LOG: &str = "queue.jsonl";
/// File name of the whole-file queue of earlier versions, carried into the log.
pub const QUEUE_FILE: &str = "queue.json";
/// Folder (inside the data folder) holding one sub-folder per job.
pub const JOBS_DIR: &str = "jobs";
/// The log is compacted once it holds more records than this and than the queue
/// has jobs: at most twice the records the queue needs, so opening it stays cheap.
pub const COMPACT_AFTER: usize = 256;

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
    /// A line of the log other than the last is damaged.
    #[error("queue log {path}:{line}: damaged record ({source}); refusing to guess what it held")]
    Damaged {
        /// The log.
        path: PathBuf,
        /// The line, from 1.
        line: usize,
        /// What did not parse.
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

/// What `queue.json` held (earlier versions), and the queue in memory.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
struct Stored {
    /// Id of the next job.
    next_id: u64,
    /// Whether the queue was paused.
    paused: bool,
    /// Every job, oldest first.
    jobs: Vec<JobInfo>,
}

/// One line of the log.
#[derive(Debug, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
enum Record<J> {
    /// A job as it now stands: replaces the job with its id, or adds it.
    Job { job: J },
    /// The paused flag.
    Paused { paused: bool },
    /// The id of the next job (written by a compaction).
    NextId { next_id: u64 },
}

/// The job queue, backed by its log.
#[derive(Debug)]
pub struct Queue {
    path: PathBuf,
    jobs_dir: PathBuf,
    stored: Stored,
    /// The log, appending.
    log: File,
    /// Records in the log.
    records: usize,
    /// Bytes of a torn last record cut off when the log was opened.
    torn_bytes: usize,
}

/// Seconds since the Unix epoch, now.
pub fn unix_now() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> QueueError {
    let path = path.to_path_buf();
    move |source| QueueError::Io { path, source }
}

/// Reads the log at `path` into `stored`: returns the records read and the bytes of
/// a torn last line (0 if none).
fn read_log(path: &Path, stored: &mut Stored) -> Result<(usize, usize), QueueError> {
    let (mut records, mut torn) = (0, 0);
    read_lines(
        path,
        |e| io(path)(e),
        |l| {
            match serde_json::from_slice::<Record<JobInfo>>(l.text) {
                // A whole record whose newline never reached the disk was not
                // acknowledged either: cut off with the torn ones.
                Ok(_) if !l.complete => torn = l.bytes,
                Ok(r) => {
                    records += 1;
                    apply(stored, r);
                }
                Err(_) if l.last => torn = l.bytes,
                Err(source) => {
                    return Err(QueueError::Damaged {
                        path: path.to_path_buf(),
                        line: l.number,
                        source,
                    })
                }
            }
            Ok(())
        },
    )?;
    Ok((records, torn))
}

fn apply(stored: &mut Stored, r: Record<JobInfo>) {
    match r {
        Record::Job { job } => {
            stored.next_id = stored.next_id.max(job.id + 1);
            // Jobs are kept in id order, so the latest ones are found from the end.
            match stored.jobs.iter().rposition(|j| j.id <= job.id) {
                Some(i) if stored.jobs[i].id == job.id => stored.jobs[i] = job,
                Some(i) => stored.jobs.insert(i + 1, job),
                None => stored.jobs.insert(0, job),
            }
        }
        Record::Paused { paused } => stored.paused = paused,
        Record::NextId { next_id } => stored.next_id = stored.next_id.max(next_id),
    }
}

/// Writes `stored` whole as a log atomically: `path.tmp`, fsync, rename, fsync of the
/// folder. Returns the records written.
fn write_snapshot(path: &Path, stored: &Stored) -> Result<usize, QueueError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    {
        let f = File::create(&tmp).map_err(io(&tmp))?;
        let mut w = BufWriter::new(f);
        let mut line = |r: &Record<&JobInfo>| -> std::io::Result<()> {
            serde_json::to_writer(&mut w, r)?;
            w.write_all(b"\n")
        };
        line(&Record::NextId {
            next_id: stored.next_id,
        })
        .map_err(io(&tmp))?;
        line(&Record::Paused {
            paused: stored.paused,
        })
        .map_err(io(&tmp))?;
        for job in &stored.jobs {
            line(&Record::Job { job }).map_err(io(&tmp))?;
        }
        let f = w.into_inner().map_err(|e| io(&tmp)(e.into_error()))?;
        f.sync_all().map_err(io(&tmp))?;
    }
    fs::rename(&tmp, path).map_err(io(path))?;
    sync_dir(path)?;
    Ok(2 + stored.jobs.len())
}

/// Makes a rename or a new file in `path`'s folder durable.
fn sync_dir(path: &Path) -> Result<(), QueueError> {
    if let Some(dir) = path.parent() {
        OpenOptions::new()
            .read(true)
            .open(dir)
            .and_then(|d| d.sync_all())
            .map_err(io(dir))?;
    }
    Ok(())
}

impl Queue {
    /// Opens the queue in `data_dir`, creating an empty one if there is none; a torn
    /// last record is cut off ([`Queue::torn_bytes`]).
    pub fn open(data_dir: &Path) -> Result<Self, QueueError> {
        let path = data_dir.join(QUEUE_LOG);
        let jobs_dir = data_dir.join(JOBS_DIR);
        fs::create_dir_all(&jobs_dir).map_err(io(&jobs_dir))?;
        let mut stored = Stored {
            next_id: 1,
            ..Stored::default()
        };
        let (records, torn_bytes) = if path.exists() {
            read_log(&path, &mut stored)?
        } else {
            // A new queue, or one stored whole by an earlier version: carried into a
            // new log, then the old file is removed.
            let old = data_dir.join(QUEUE_FILE);
            match fs::read_to_string(&old) {
                Ok(text) => {
                    stored = serde_json::from_str(&text).map_err(|source| QueueError::Corrupt {
                        path: old.clone(),
                        source,
                    })?;
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(io(&old)(e)),
            }
            let n = write_snapshot(&path, &stored)?;
            if old.exists() {
                fs::remove_file(&old).map_err(io(&old))?;
                sync_dir(&old)?;
            }
            (n, 0)
        };
        let log = hopbench_bench::campaign::line_log::open_append_cutting(&path, torn_bytes as u64)
            .map_err(io(&path))?;
        Ok(Self {
            path,
            jobs_dir,
            stored,
            log,
            records,
            torn_bytes,
        })
    }

    /// Bytes of a torn last record cut off when the log was opened (a crash in the
    /// middle of an append; 0 if none): the daemon warns about it.
    pub fn torn_bytes(&self) -> usize {
        self.torn_bytes
    }

    /// Path of the log.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one record and syncs it to disk; compacts the log when it has grown
    /// to more records than [`COMPACT_AFTER`] and than twice the jobs.
    fn append(&mut self, record: &Record<&JobInfo>) -> Result<(), QueueError> {
        let mut line = serde_json::to_vec(record).map_err(|e| io(&self.path)(e.into()))?;
        line.push(b'\n');
        self.log
            .write_all(&line)
            .and_then(|()| self.log.sync_data())
            .map_err(io(&self.path))?;
        self.records += 1;
        if self.records > COMPACT_AFTER.max(2 * self.stored.jobs.len()) {
            self.compact()?;
        }
        Ok(())
    }

    /// Rewrites the log as the queue now stands (atomically) and appends to the new
    /// one.
    pub fn compact(&mut self) -> Result<(), QueueError> {
        self.records = write_snapshot(&self.path, &self.stored)?;
        self.log = OpenOptions::new()
            .append(true)
            .open(&self.path)
            .map_err(io(&self.path))?;
        Ok(())
    }

    /// Appends the job with this id as it now stands.
    fn save_job(&mut self, id: u64) -> Result<JobInfo, QueueError> {
        let job = self.get(id).ok_or(QueueError::NoSuchJob(id))?.clone();
        self.append(&Record::Job { job: &job })?;
        Ok(job)
    }

    /// Every job, oldest first.
    pub fn jobs(&self) -> &[JobInfo] {
        &self.stored.jobs
    }

    /// The job with this id.
    pub fn get(&self, id: u64) -> Option<&JobInfo> {
        // Jobs are kept in id order.
        let i = self.stored.jobs.binary_search_by_key(&id, |j| j.id).ok()?;
        self.stored.jobs.get(i)
    }

    /// Whether the queue is paused.
    pub fn paused(&self) -> bool {
        self.stored.paused
    }

    /// Pauses or resumes the queue and saves it.
    pub fn set_paused(&mut self, paused: bool) -> Result<(), QueueError> {
        self.stored.paused = paused;
        self.append(&Record::Paused { paused })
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
        self.stored.jobs.push(job);
        self.save_job(id)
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
        let id = job.id;
        Ok(Some((self.save_job(id)?, resume)))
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
        self.save_job(id)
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
        for &id in &failed {
            self.save_job(id)?;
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

    fn lines(dir: &Path) -> Vec<String> {
        fs::read_to_string(dir.join(QUEUE_LOG))
            .unwrap()
            .lines()
            .map(str::to_string)
            .collect()
    }

    /// A queue opened in `dir` with two brakes submitted (jobs 1 and 2).
    fn two_brakes_queued(dir: &Path) -> Queue {
        let mut q = Queue::open(dir).unwrap();
        q.submit(brake()).unwrap();
        q.submit(brake()).unwrap();
        q
    }

    #[test]
    fn each_change_appends_one_record_and_the_log_is_the_queue() {
        let dir = tempfile::tempdir().unwrap();
        let mut q = Queue::open(dir.path()).unwrap();
        let start = lines(dir.path()).len();
        q.submit(brake()).unwrap();
        q.submit(brake()).unwrap();
        q.start_next().unwrap();
        q.set_progress(1, Progress { done: 1, total: 4 });
        q.set_paused(true).unwrap();
        q.finish(1, JobState::Done, None, Some(serde_json::json!({"x": 1})))
            .unwrap();
        let all = lines(dir.path());
        assert_eq!(all.len(), start + 5, "{all:?}");
        let last: serde_json::Value = serde_json::from_str(all.last().unwrap()).unwrap();
        assert_eq!(last["op"], "job");
        assert_eq!(last["job"]["state"], "done");
        // The progress went with the next change of its job.
        assert_eq!(last["job"]["progress"]["done"], 1);
        let again = Queue::open(dir.path()).unwrap();
        assert_eq!(again.jobs(), q.jobs());
        assert!(again.paused());
        assert_eq!(again.torn_bytes(), 0);
        assert!(!dir.path().join("queue.jsonl.tmp").exists());
    }

    #[test]
    fn a_torn_last_record_is_cut_off_and_the_queue_goes_on() {
        let dir = tempfile::tempdir().unwrap();
        let mut q = two_brakes_queued(dir.path());
        q.start_next().unwrap();
        drop(q);
        let path = dir.path().join(QUEUE_LOG);
        let whole = fs::read(&path).unwrap();
        // A crash in the middle of appending job 2's start.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(br#"{"op":"job","job":{"id":2,"spec""#).unwrap();
        drop(f);
        let mut q = Queue::open(dir.path()).unwrap();
        assert_eq!(q.torn_bytes(), 32);
        assert_eq!(
            fs::read(&path).unwrap(),
            whole,
            "cut back to the last record"
        );
        assert_eq!(q.running().unwrap().id, 1);
        assert_eq!(q.get(2).unwrap().state, JobState::Queued);
        // Appending goes on line-aligned and the next open is clean.
        assert_eq!(q.submit(brake()).unwrap().id, 3);
        let q = Queue::open(dir.path()).unwrap();
        assert_eq!(q.torn_bytes(), 0);
        assert_eq!(q.jobs().len(), 3);
    }

    #[test]
    fn a_whole_record_without_its_newline_was_not_acknowledged_and_is_cut() {
        let dir = tempfile::tempdir().unwrap();
        drop(two_brakes_queued(dir.path()));
        let path = dir.path().join(QUEUE_LOG);
        let len = fs::metadata(&path).unwrap().len();
        OpenOptions::new()
            .write(true)
            .open(&path)
            .unwrap()
            .set_len(len - 1)
            .unwrap();
        let q = Queue::open(dir.path()).unwrap();
        assert!(q.torn_bytes() > 0);
        assert_eq!(q.jobs().len(), 1);
        assert_eq!(q.jobs()[0].id, 1);
    }

    #[test]
    fn a_damaged_record_before_the_last_is_refused_with_its_line() {
        let dir = tempfile::tempdir().unwrap();
        drop(two_brakes_queued(dir.path()));
        let path = dir.path().join(QUEUE_LOG);
        let text = fs::read_to_string(&path).unwrap();
        fs::write(&path, text.replacen("\"id\":1", "\"id\":", 1)).unwrap();
        let e = Queue::open(dir.path()).unwrap_err();
        assert!(matches!(e, QueueError::Damaged { line: 3, .. }), "{e:?}");
        assert!(e.to_string().contains("queue.jsonl:3"), "{e}");
    }

    #[test]
    fn the_log_is_compacted_when_it_grows_and_keeps_every_job() {
        let dir = tempfile::tempdir().unwrap();
        let mut q = Queue::open(dir.path()).unwrap();
        q.submit(brake()).unwrap();
        // Pausing back and forth: records that change nothing in the end.
        for k in 0..COMPACT_AFTER {
            q.set_paused(k % 2 == 0).unwrap();
        }
        let n = lines(dir.path()).len();
        assert!(n <= COMPACT_AFTER, "compacted: {n} lines");
        q.finish(1, JobState::Failed, Some("x".into()), None)
            .unwrap();
        let again = Queue::open(dir.path()).unwrap();
        assert_eq!(again.jobs(), q.jobs());
        assert_eq!(again.paused(), q.paused());
        // A long queue is compacted only past twice its jobs.
        for _ in 0..COMPACT_AFTER {
            q.submit(brake()).unwrap();
        }
        let jobs = q.jobs().len();
        assert!(lines(dir.path()).len() <= 2 * jobs + 2);
        // A stale temporary file from a crash mid-compaction does not matter.
        fs::write(dir.path().join("queue.jsonl.tmp"), "{torn").unwrap();
        let mut again = Queue::open(dir.path()).unwrap();
        assert_eq!(again.jobs(), q.jobs());
        assert_eq!(again.submit(brake()).unwrap().id, jobs as u64 + 1);
        // A compaction that cannot write leaves the log whole (a folder squats the
        // temporary name).
        fs::remove_file(dir.path().join("queue.jsonl.tmp")).unwrap();
        fs::create_dir(dir.path().join("queue.jsonl.tmp")).unwrap();
        let before = fs::read_to_string(dir.path().join(QUEUE_LOG)).unwrap();
        assert!(again.compact().is_err());
        assert_eq!(
            fs::read_to_string(dir.path().join(QUEUE_LOG)).unwrap(),
            before
        );
    }

    #[test]
    fn a_queue_stored_whole_by_an_earlier_version_is_carried_into_the_log() {
        let dir = tempfile::tempdir().unwrap();
        let mut q = two_brakes_queued(dir.path());
        q.start_next().unwrap();
        let jobs = q.jobs().to_vec();
        drop(q);
        fs::remove_file(dir.path().join(QUEUE_LOG)).unwrap();
        let old = serde_json::json!({"next_id": 7, "paused": true, "jobs": jobs});
        fs::write(dir.path().join(QUEUE_FILE), old.to_string()).unwrap();
        let mut q = Queue::open(dir.path()).unwrap();
        assert_eq!(q.jobs(), jobs.as_slice());
        assert!(q.paused());
        assert!(!dir.path().join(QUEUE_FILE).exists(), "carried over once");
        assert_eq!(q.submit(brake()).unwrap().id, 7, "ids go on from next_id");
        let q = Queue::open(dir.path()).unwrap();
        assert_eq!(q.jobs().len(), 3);
        assert_eq!(q.running().unwrap().id, 1);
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
