//! The journal of a run folder: an append-only JSON-lines file in the output folder
//! of a campaign or a traverse ([`super::run_folder`]).
//!
//! The first line says which kind of run the folder holds, names the campaign, and
//! keeps the checksum of the run's key input (a campaign's resolved plan, a
//! traverse's parameters); every further line is one finished experiment attempt (id, attempt number, recording,
//! its SHA-256, outcome, verdict, reason, whether the brake fired on the settle timeout). Each line is written whole and synced to
//! disk before the next experiment starts, so a crash loses at most the experiment in
//! progress. A torn last line (a crash in the middle of a write) is tolerated: it is
//! cut off when the journal is reopened. A damaged line anywhere else is refused,
//! since dropping it would lose a finished experiment.
use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::line_log;
use sha2::{Digest, Sha256};

/// File name of the journal inside the output folder.
pub const JOURNAL_FILE: &str = "journal.jsonl";

/// Why the journal could not be used.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    /// Reading or writing failed.
    #[error("journal {path}: {source}")]
    Io {
        /// The journal (or recording) file.
        path: PathBuf,
        /// What the system said.
        source: std::io::Error,
    },
    /// A line other than the last could not be read.
    #[error("journal {path}:{line}: damaged entry ({reason}); refusing to guess what it held")]
    Damaged {
        /// The journal.
        path: PathBuf,
        /// The line, from 1.
        line: usize,
        /// What is wrong with it.
        #[source]
        reason: DamagedLine,
    },
    /// The journal does not start with a header.
    #[error("journal {0}: no header on its first line")]
    NoHeader(PathBuf),
    /// A new run was asked for in a folder that already has a journal.
    #[error("{0} already holds a journal: use --resume to continue it, or another --out")]
    Exists(PathBuf),
    /// Resume was asked for but there is no journal.
    #[error("nothing to resume: {0} has no journal")]
    Missing(PathBuf),
}

/// What is wrong with a damaged journal line.
#[derive(Debug, thiserror::Error)]
pub enum DamagedLine {
    /// The line is not UTF-8.
    #[error("{0}")]
    Utf8(#[from] std::str::Utf8Error),
    /// The line is not a journal record.
    #[error("{0}")]
    Json(#[from] serde_json::Error),
    /// A header after the first line.
    #[error("a second header")]
    SecondHeader,
}

/// What kind of run a folder holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunKind {
    /// A campaign ([`super::runner`]).
    Campaign,
    /// A traverse ([`super::traverse`]).
    Traverse,
}

impl RunKind {
    /// The kind's name as the journal writes it.
    pub fn as_str(self) -> &'static str {
        match self {
            RunKind::Campaign => "campaign",
            RunKind::Traverse => "traverse",
        }
    }
}

impl std::fmt::Display for RunKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The campaign name that journals written before the header had a kind carried for
/// a traverse.
pub const LEGACY_TRAVERSE_NAME: &str = "traverse";

/// The first line: which run, and which key input, the journal belongs to.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(from = "RawHeader")]
pub struct JournalHeader {
    /// What the folder holds.
    pub run: RunKind,
    /// Campaign name (none for a traverse).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub campaign: Option<String>,
    /// SHA-256 of the run's key input (a campaign's resolved plan, a traverse's
    /// parameters, as stored in the folder), so a resume with other inputs is refused.
    pub plan_sha256: String,
    /// hopbench version that started the run.
    pub host_version: String,
}

/// The header as read: journals written before the header had a kind lack `run`.
#[derive(Deserialize)]
struct RawHeader {
    #[serde(default)]
    run: Option<RunKind>,
    #[serde(default)]
    campaign: Option<String>,
    plan_sha256: String,
    host_version: String,
}

impl From<RawHeader> for JournalHeader {
    fn from(raw: RawHeader) -> Self {
        let (run, campaign) = match raw.run {
            Some(run) => (run, raw.campaign),
            // An old journal: a traverse wrote its marker in place of a campaign name.
            None if raw.campaign.as_deref() == Some(LEGACY_TRAVERSE_NAME) => {
                (RunKind::Traverse, None)
            }
            None => (RunKind::Campaign, raw.campaign),
        };
        JournalHeader {
            run,
            campaign,
            plan_sha256: raw.plan_sha256,
            host_version: raw.host_version,
        }
    }
}

/// What became of one experiment attempt, as the replay scored it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttemptVerdict {
    /// Landed within the tolerance.
    Pass,
    /// Within the tolerance by less than the marginal band.
    Marginal,
    /// Outside the tolerance.
    Fail,
    /// Not scorable (gap in the brake window, fault, Nack, aborted): retried.
    Invalid,
}

/// One finished experiment attempt.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JournalEntry {
    /// Experiment id from the plan.
    pub id: String,
    /// Attempt number, from 1.
    pub attempt: u32,
    /// Recording, relative to the output folder.
    pub file: String,
    /// SHA-256 of the recording, hex.
    pub sha256: String,
    /// Whether the device ran the experiment to its end.
    pub outcome: hopbench_recording::Outcome,
    /// The replay's verdict.
    pub verdict: AttemptVerdict,
    /// Why the attempt is invalid or was aborted, if it is.
    pub reason: Option<String>,
    /// Whether the brake fired on the settle timeout, as the replay read it from the
    /// recording; `None` when no brake was recorded, and in journals written before
    /// this field.
    #[serde(default)]
    pub settle_timeout: Option<bool>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum Line {
    /// Journals written before the header had a kind tagged it `campaign`.
    #[serde(alias = "campaign")]
    Header(JournalHeader),
    Experiment(JournalEntry),
}

/// An open journal, appending.
#[derive(Debug)]
pub struct Journal {
    path: PathBuf,
    file: File,
}

/// What a reopened journal held.
#[derive(Debug, Clone, PartialEq)]
pub struct JournalContents {
    /// Its header.
    pub header: JournalHeader,
    /// Every complete entry, in the order written.
    pub entries: Vec<JournalEntry>,
    /// Bytes of a torn last line that were cut off (0 if none).
    pub torn_bytes: usize,
}

impl JournalContents {
    /// Attempts per experiment id, in attempt order.
    pub fn attempts(&self) -> BTreeMap<&str, Vec<&JournalEntry>> {
        let mut map: BTreeMap<&str, Vec<&JournalEntry>> = BTreeMap::new();
        for e in &self.entries {
            map.entry(e.id.as_str()).or_default().push(e);
        }
        for v in map.values_mut() {
            v.sort_by_key(|e| e.attempt);
        }
        map
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> JournalError + '_ {
    move |source| JournalError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl Journal {
    /// Starts a new journal in `dir` with `header`; refuses if one exists.
    pub fn create(dir: &Path, header: &JournalHeader) -> Result<Self, JournalError> {
        let path = dir.join(JOURNAL_FILE);
        let file = OpenOptions::new()
            .append(true)
            .create_new(true)
            .open(&path)
            .map_err(|e| {
                if e.kind() == std::io::ErrorKind::AlreadyExists {
                    JournalError::Exists(dir.to_path_buf())
                } else {
                    JournalError::Io {
                        path: path.clone(),
                        source: e,
                    }
                }
            })?;
        let mut journal = Journal { path, file };
        journal.write_line(&Line::Header(header.clone()))?;
        // The directory entry of the new file must survive a crash too.
        if let Ok(d) = File::open(dir) {
            let _ = d.sync_all();
        }
        Ok(journal)
    }

    /// Reopens the journal in `dir` for appending, cutting off a torn last line.
    pub fn reopen(dir: &Path) -> Result<(Self, JournalContents), JournalError> {
        let mut entries = Vec::new();
        let (journal, header, torn_bytes) = Self::reopen_with(dir, |e| entries.push(e))?;
        Ok((
            journal,
            JournalContents {
                header,
                entries,
                torn_bytes,
            },
        ))
    }

    /// [`Journal::reopen`] streaming its entries to `visit` ([`Journal::read_with`])
    /// instead of collecting them. Returns the journal, its header and the bytes of
    /// the torn last line that were cut off (0 if none).
    pub fn reopen_with(
        dir: &Path,
        visit: impl FnMut(JournalEntry),
    ) -> Result<(Self, JournalHeader, usize), JournalError> {
        let path = dir.join(JOURNAL_FILE);
        if !path.exists() {
            return Err(JournalError::Missing(dir.to_path_buf()));
        }
        let (header, torn_bytes) = Self::read_with(&path, visit)?;
        let file = line_log::open_append_cutting(&path, torn_bytes as u64).map_err(io(&path))?;
        Ok((Journal { path, file }, header, torn_bytes))
    }

    /// Reads a journal without opening it for writing.
    pub fn read(path: &Path) -> Result<JournalContents, JournalError> {
        let mut entries = Vec::new();
        let (header, torn_bytes) = Self::read_with(path, |e| entries.push(e))?;
        Ok(JournalContents {
            header,
            entries,
            torn_bytes,
        })
    }

    /// Reads a journal streaming, line by line: `visit` gets every complete entry in
    /// the order written, and only one line is held at a time, so reading a long
    /// campaign's journal does not hold it whole. Returns the header and the bytes of
    /// a torn last line (0 if none); the same rules as [`Journal::read`].
    pub fn read_with(
        path: &Path,
        mut visit: impl FnMut(JournalEntry),
    ) -> Result<(JournalHeader, usize), JournalError> {
        let mut header = None;
        let mut torn_bytes = 0;
        line_log::read_lines(
            path,
            |e| io(path)(e),
            |l| {
                let parsed = std::str::from_utf8(l.text)
                    .map_err(DamagedLine::from)
                    .and_then(|s| serde_json::from_str::<Line>(s).map_err(DamagedLine::from));
                match parsed {
                    // A whole record whose newline never reached the disk: keep it out
                    // so that appending stays line-aligned; it is rewritten.
                    Ok(_) if !l.complete => torn_bytes = l.bytes,
                    Ok(Line::Header(h)) if header.is_none() && l.number == 1 => header = Some(h),
                    Ok(Line::Header(_)) => {
                        return Err(JournalError::Damaged {
                            path: path.to_path_buf(),
                            line: l.number,
                            reason: DamagedLine::SecondHeader,
                        })
                    }
                    Ok(Line::Experiment(e)) => {
                        if header.is_none() {
                            return Err(JournalError::NoHeader(path.to_path_buf()));
                        }
                        visit(e)
                    }
                    Err(_) if l.last => torn_bytes = l.bytes,
                    Err(reason) => {
                        return Err(JournalError::Damaged {
                            path: path.to_path_buf(),
                            line: l.number,
                            reason,
                        })
                    }
                }
                Ok(())
            },
        )?;
        let header = header.ok_or_else(|| JournalError::NoHeader(path.to_path_buf()))?;
        Ok((header, torn_bytes))
    }

    /// Appends one finished attempt and syncs it to disk before returning.
    pub fn append(&mut self, entry: &JournalEntry) -> Result<(), JournalError> {
        self.write_line(&Line::Experiment(entry.clone()))
    }

    /// Appends finished attempts, in order, with one write and one sync to disk
    /// before returning (a crash in between leaves whole lines and at most a torn
    /// last one, cut off when the journal is read). Nothing is written for none.
    pub fn append_all(&mut self, entries: &[JournalEntry]) -> Result<(), JournalError> {
        if entries.is_empty() {
            return Ok(());
        }
        let mut text = String::new();
        for e in entries {
            text.push_str(
                &serde_json::to_string(&Line::Experiment(e.clone()))
                    .expect("journal lines serialize"),
            );
            text.push('\n');
        }
        self.file
            .write_all(text.as_bytes())
            .and_then(|()| self.file.sync_data())
            .map_err(io(&self.path))
    }

    fn write_line(&mut self, line: &Line) -> Result<(), JournalError> {
        let mut text = serde_json::to_string(line).expect("journal lines serialize");
        text.push('\n');
        self.file
            .write_all(text.as_bytes())
            .and_then(|()| self.file.sync_data())
            .map_err(io(&self.path))
    }

    /// Path of the journal file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// SHA-256 of a file's contents, lower-case hex.
pub fn sha256_file(path: &Path) -> Result<String, JournalError> {
    let mut reader = BufReader::with_capacity(1 << 16, File::open(path).map_err(io(path))?);
    let mut hasher = Sha256::new();
    loop {
        let buf = reader.fill_buf().map_err(io(path))?;
        if buf.is_empty() {
            break;
        }
        hasher.update(buf);
        let n = buf.len();
        reader.consume(n);
    }
    Ok(hex(&hasher.finalize()))
}

/// SHA-256 of bytes, lower-case hex.
pub fn sha256_bytes(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

/// A SHA-256 digest (or any bytes) in lower-case hex, as the journal writes it.
pub fn sha256_hex(digest: &[u8]) -> String {
    hex(digest)
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use hopbench_recording::Outcome;

    fn header() -> JournalHeader {
        JournalHeader {
            run: RunKind::Campaign,
            campaign: Some("t".into()),
            plan_sha256: "abc".into(),
            host_version: "0".into(),
        }
    }

    fn entry(id: &str, attempt: u32, verdict: AttemptVerdict) -> JournalEntry {
        JournalEntry {
            id: id.into(),
            attempt,
            file: format!("{id}.mcap"),
            sha256: sha256_bytes(id.as_bytes()),
            outcome: Outcome::Completed,
            verdict,
            reason: None,
            settle_timeout: None,
        }
    }

    #[test]
    fn round_trip_and_attempts() {
        let dir = tempfile::tempdir().unwrap();
        let mut j = Journal::create(dir.path(), &header()).unwrap();
        j.append(&entry("a", 1, AttemptVerdict::Invalid)).unwrap();
        j.append(&entry("b", 1, AttemptVerdict::Pass)).unwrap();
        j.append(&entry("a", 2, AttemptVerdict::Fail)).unwrap();
        drop(j);
        let (_, c) = Journal::reopen(dir.path()).unwrap();
        assert_eq!(c.header, header());
        assert_eq!(c.entries.len(), 3);
        assert_eq!(c.torn_bytes, 0);
        let a = c.attempts();
        assert_eq!(a["a"].len(), 2);
        assert_eq!(a["a"][1].verdict, AttemptVerdict::Fail);
        assert_eq!(a["b"][0].verdict, AttemptVerdict::Pass);
    }

    #[test]
    fn entries_appended_together_read_back_as_appended_one_by_one() {
        let dir = tempfile::tempdir().unwrap();
        let entries = [
            entry("a", 1, AttemptVerdict::Invalid),
            entry("b", 1, AttemptVerdict::Pass),
            entry("a", 2, AttemptVerdict::Fail),
        ];
        let mut j = Journal::create(dir.path(), &header()).unwrap();
        j.append(&entries[0]).unwrap();
        let before = std::fs::read(j.path()).unwrap();
        j.append_all(&[]).unwrap();
        assert_eq!(std::fs::read(j.path()).unwrap(), before, "nothing for none");
        j.append_all(&entries[1..]).unwrap();
        let together = std::fs::read(j.path()).unwrap();
        drop(j);
        let (_, c) = Journal::reopen(dir.path()).unwrap();
        assert_eq!(c.entries, entries);
        assert_eq!(c.torn_bytes, 0);
        // The same bytes as appending each.
        let other = tempfile::tempdir().unwrap();
        let mut j = Journal::create(other.path(), &header()).unwrap();
        for e in &entries {
            j.append(e).unwrap();
        }
        assert_eq!(std::fs::read(j.path()).unwrap(), together);
    }

    #[test]
    fn torn_last_line_is_cut_and_appending_continues() {
        let dir = tempfile::tempdir().unwrap();
        let mut j = Journal::create(dir.path(), &header()).unwrap();
        j.append(&entry("a", 1, AttemptVerdict::Pass)).unwrap();
        drop(j);
        let path = dir.path().join(JOURNAL_FILE);
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(br#"{"kind":"experiment","id":"b","att"#)
            .unwrap();
        drop(f);
        let (mut j, c) = Journal::reopen(dir.path()).unwrap();
        assert_eq!(c.entries.len(), 1);
        assert!(c.torn_bytes > 0);
        j.append(&entry("b", 1, AttemptVerdict::Pass)).unwrap();
        drop(j);
        let c = Journal::read(&path).unwrap();
        assert_eq!(c.torn_bytes, 0);
        assert_eq!(
            c.entries.iter().map(|e| e.id.as_str()).collect::<Vec<_>>(),
            ["a", "b"]
        );
    }

    #[test]
    fn complete_record_without_newline_is_cut() {
        let dir = tempfile::tempdir().unwrap();
        let mut j = Journal::create(dir.path(), &header()).unwrap();
        j.append(&entry("a", 1, AttemptVerdict::Pass)).unwrap();
        drop(j);
        let path = dir.path().join(JOURNAL_FILE);
        let len = std::fs::metadata(&path).unwrap().len();
        OpenOptions::new()
            .write(true)
            .open(&path)
            .unwrap()
            .set_len(len - 1)
            .unwrap();
        let (_, c) = Journal::reopen(dir.path()).unwrap();
        assert!(c.entries.is_empty());
        assert!(c.torn_bytes > 0);
    }

    #[test]
    fn damaged_middle_line_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut j = Journal::create(dir.path(), &header()).unwrap();
        j.append(&entry("a", 1, AttemptVerdict::Pass)).unwrap();
        j.append(&entry("b", 1, AttemptVerdict::Pass)).unwrap();
        drop(j);
        let path = dir.path().join(JOURNAL_FILE);
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, text.replacen("\"id\":\"a\"", "\"id\":", 1)).unwrap();
        match Journal::reopen(dir.path()) {
            Err(JournalError::Damaged { line, .. }) => assert_eq!(line, 2),
            other => panic!("expected a damaged line, got {other:?}"),
        }
    }

    #[test]
    fn create_refuses_existing_and_reopen_needs_one() {
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(
            Journal::reopen(dir.path()),
            Err(JournalError::Missing(_))
        ));
        Journal::create(dir.path(), &header()).unwrap();
        assert!(matches!(
            Journal::create(dir.path(), &header()),
            Err(JournalError::Exists(_))
        ));
        std::fs::write(dir.path().join(JOURNAL_FILE), "").unwrap();
        assert!(matches!(
            Journal::reopen(dir.path()),
            Err(JournalError::NoHeader(_))
        ));
    }

    #[test]
    fn checksums() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x");
        std::fs::write(&p, b"abc").unwrap();
        let want = "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad";
        assert_eq!(sha256_file(&p).unwrap(), want);
        assert_eq!(sha256_bytes(b"abc"), want);
    }

    #[test]
    fn the_header_says_its_kind_and_a_traverse_has_no_campaign_name() {
        let dir = tempfile::tempdir().unwrap();
        let traverse = JournalHeader {
            run: RunKind::Traverse,
            campaign: None,
            plan_sha256: "abc".into(),
            host_version: "0".into(),
        };
        Journal::create(dir.path(), &traverse).unwrap();
        let path = dir.path().join(JOURNAL_FILE);
        let text = std::fs::read_to_string(&path).unwrap();
        let first: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
        assert_eq!(first["kind"], "header");
        assert_eq!(first["run"], "traverse");
        assert!(first.get("campaign").is_none(), "{first}");
        assert_eq!(Journal::read(&path).unwrap().header, traverse);
    }

    #[test]
    fn headers_written_before_the_kind_are_read_by_their_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(JOURNAL_FILE);
        let line = r#"{"kind":"experiment","id":"a","attempt":1,"file":"a.mcap","sha256":"00","outcome":"completed","verdict":"pass","reason":null}"#;
        let old = |name: &str| {
            format!(
                "{{\"kind\":\"campaign\",\"campaign\":\"{name}\",\"plan_sha256\":\"abc\",\"host_version\":\"0.1.0\"}}\n{line}\n"
            )
        };
        std::fs::write(&path, old("quick")).unwrap();
        let c = Journal::read(&path).unwrap();
        assert_eq!(c.header.run, RunKind::Campaign);
        assert_eq!(c.header.campaign.as_deref(), Some("quick"));
        assert_eq!(c.header.plan_sha256, "abc");
        assert_eq!(c.entries.len(), 1);
        std::fs::write(&path, old(LEGACY_TRAVERSE_NAME)).unwrap();
        let c = Journal::read(&path).unwrap();
        assert_eq!(c.header.run, RunKind::Traverse);
        assert_eq!(c.header.campaign, None);
        // Appending to an old journal keeps it readable.
        let (mut j, _) = Journal::reopen(dir.path()).unwrap();
        j.append(&entry("b", 1, AttemptVerdict::Pass)).unwrap();
        assert_eq!(Journal::read(&path).unwrap().entries.len(), 2);
    }

    #[test]
    fn a_second_header_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        Journal::create(dir.path(), &header()).unwrap();
        let path = dir.path().join(JOURNAL_FILE);
        let text = std::fs::read_to_string(&path).unwrap();
        std::fs::write(&path, format!("{text}{text}{text}")).unwrap();
        match Journal::read(&path) {
            Err(e @ JournalError::Damaged { line: 2, .. }) => {
                assert!(e.to_string().contains("a second header"), "{e}");
                assert!(std::error::Error::source(&e).is_some());
            }
            other => panic!("expected a damaged line, got {other:?}"),
        }
    }
}
