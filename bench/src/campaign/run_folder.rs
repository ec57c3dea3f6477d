//! The run folder: the output folder of a campaign or a traverse, and every rule about
//! it, shared by both.
//!
//! A run folder holds the run's stored inputs, its journal ([`super::journal`]) and
//! its recordings. A new run needs a folder with neither a journal nor recordings;
//! its inputs are written and synced to disk before the journal is started. The
//! journal header records the kind of run and the checksum of the run's *key input*
//! (a campaign's resolved plan, a traverse's parameters).
//!
//! A resume checks, in this order, that the folder has a journal, that it belongs to
//! a run of the requested kind, that the stored key input is the one its journal
//! names, that it equals the requested one, and that every journaled recording is
//! intact. It then deletes what the interrupted run left unfinished (`.mcap.partial`
//! files and recordings finished but never journaled): they are flown again.
use std::collections::BTreeSet;
use std::io::Write;
use std::path::{Path, PathBuf};

use super::journal::{
    sha256_bytes, sha256_file, Journal, JournalEntry, JournalError, JournalHeader, RunKind,
    JOURNAL_FILE,
};

/// Extension of a finished recording.
const RECORDING: &str = ".mcap";
/// Extension of a recording being written.
const PARTIAL: &str = ".mcap.partial";

/// Recording file name of an attempt, relative to the run folder: `ID.mcap` for
/// the first, `ID.aN.mcap` for attempt N (a retry of a campaign experiment, another
/// attempt at a traverse hop).
pub fn recording_name(id: &str, attempt: u32) -> String {
    if attempt <= 1 {
        format!("{id}{RECORDING}")
    } else {
        format!("{id}.a{attempt}{RECORDING}")
    }
}

/// A file stored in the run folder when the run starts.
#[derive(Debug, Clone, Copy)]
pub struct StoredInput<'a> {
    /// File name inside the folder.
    pub name: &'a str,
    /// Its contents.
    pub contents: &'a [u8],
}

/// What a run folder is opened for: the kind of run and the inputs it is flown with.
#[derive(Debug, Clone, Copy)]
pub struct RunInputs<'a> {
    /// Campaign or traverse.
    pub kind: RunKind,
    /// The campaign's name (none for a traverse).
    pub campaign: Option<&'a str>,
    /// The input that decides what is flown: its checksum is journaled, and a resume
    /// with other contents is refused.
    pub key: StoredInput<'a>,
    /// Further inputs stored for the record (campaign file, robot file).
    pub others: &'a [StoredInput<'a>],
}

impl RunInputs<'_> {
    /// The journal header of a new run with these inputs.
    pub fn header(&self) -> JournalHeader {
        JournalHeader {
            run: self.kind,
            campaign: self.campaign.map(str::to_string),
            plan_sha256: sha256_bytes(self.key.contents),
            host_version: env!("CARGO_PKG_VERSION").to_string(),
        }
    }
}

/// A run folder opened for appending.
#[derive(Debug)]
pub struct OpenedRun {
    /// The journal, appending.
    pub journal: Journal,
    /// The attempts journaled by earlier runs (none for a new run).
    pub entries: Vec<JournalEntry>,
    /// Unfinished recordings of an earlier run that were deleted, sorted.
    pub discarded: Vec<String>,
}

/// Why a run folder could not be used.
#[derive(Debug, thiserror::Error)]
pub enum RunFolderError {
    /// The journal could not be used.
    #[error(transparent)]
    Journal(#[from] JournalError),
    /// A file of the folder could not be written, read or deleted.
    #[error("{path}: {source}")]
    Io {
        /// The folder or file.
        path: PathBuf,
        /// What the system said.
        source: std::io::Error,
    },
    /// A stored input could not be written (full disk, read-only folder); nothing
    /// is left under its name.
    #[error("{op} {path}: {source}")]
    Write {
        /// What was being done: creating, writing, syncing or renaming into place.
        op: &'static str,
        /// The file.
        path: PathBuf,
        /// What the system said.
        source: std::io::Error,
    },
    /// A new run in a folder that already holds recordings.
    #[error("{0}: already holds recordings; choose an empty --out folder")]
    Occupied(PathBuf),
    /// A resume of one kind of run in the folder of another.
    #[error(
        "cannot resume {dir} as a {wanted}: its journal belongs to a {found}; use another --out"
    )]
    WrongKind {
        /// The folder.
        dir: PathBuf,
        /// The kind asked for.
        wanted: RunKind,
        /// The kind its journal names.
        found: RunKind,
    },
    /// The stored key input is not the one the journal names (edited or replaced).
    #[error("cannot resume {dir}: its journal does not belong to the {kind} described in {file}")]
    Inconsistent {
        /// The folder.
        dir: PathBuf,
        /// The kind of run.
        kind: RunKind,
        /// The stored key input.
        file: String,
    },
    /// A resume with a key input other than the one the run was started with.
    #[error(
        "cannot resume {dir}: the {run} there was started with another {file}; use another --out"
    )]
    InputChanged {
        /// The folder.
        dir: PathBuf,
        /// The key input's file name.
        file: String,
        /// What the folder holds of it (as text, for naming the differences).
        stored: String,
        /// The kind of run.
        run: RunKind,
        /// The campaign its journal names (none for a traverse).
        campaign: Option<String>,
    },
    /// A journaled recording is missing or no longer matches its checksum.
    #[error("journaled recording {0} is missing or changed since it was written; refusing to resume over it")]
    RecordingChanged(PathBuf),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> RunFolderError + '_ {
    move |source| RunFolderError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes `bytes` to `path` atomically and syncs them to disk before returning:
/// into `path.tmp` first, renamed over `path` once complete, so a full disk or a
/// crash never leaves a short or empty file under the real name (the temporary file
/// is removed when the write fails).
pub fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), RunFolderError> {
    write_synced_with(path, bytes, |f, b| f.write_all(b))
}

/// [`write_synced`] with the write of the contents given (tests inject a failing
/// one, as a full disk would be).
fn write_synced_with(
    path: &Path,
    bytes: &[u8],
    write: impl FnOnce(&mut std::fs::File, &[u8]) -> std::io::Result<()>,
) -> Result<(), RunFolderError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let failed = |op: &'static str, source: std::io::Error| {
        let _ = std::fs::remove_file(&tmp);
        RunFolderError::Write {
            op,
            path: path.to_path_buf(),
            source,
        }
    };
    let mut f = std::fs::File::create(&tmp).map_err(|e| failed("creating", e))?;
    write(&mut f, bytes).map_err(|e| failed("writing", e))?;
    f.sync_all().map_err(|e| failed("syncing", e))?;
    drop(f);
    std::fs::rename(&tmp, path).map_err(|e| failed("renaming into place", e))
}

/// Opens `dir` for a new run, or with `resume` for continuing the journaled one.
pub fn open(dir: &Path, inputs: &RunInputs<'_>, resume: bool) -> Result<OpenedRun, RunFolderError> {
    if resume {
        return reopen(dir, inputs);
    }
    Ok(OpenedRun {
        journal: create(dir, inputs)?,
        entries: Vec::new(),
        discarded: Vec::new(),
    })
}

/// Starts a new run in `dir` (created if needed): refuses a folder that holds a
/// journal or recordings, stores the inputs and starts the journal.
pub fn create(dir: &Path, inputs: &RunInputs<'_>) -> Result<Journal, RunFolderError> {
    if dir.join(JOURNAL_FILE).exists() {
        return Err(JournalError::Exists(dir.to_path_buf()).into());
    }
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    for entry in std::fs::read_dir(dir).map_err(io_err(dir))? {
        let name = entry.map_err(io_err(dir))?.file_name();
        let name = name.to_string_lossy();
        if name.ends_with(RECORDING) || name.ends_with(PARTIAL) {
            return Err(RunFolderError::Occupied(dir.to_path_buf()));
        }
    }
    for input in inputs.others.iter().chain([&inputs.key]) {
        write_synced(&dir.join(input.name), input.contents)?;
    }
    Ok(Journal::create(dir, &inputs.header())?)
}

/// Reopens the run journaled in `dir` after checking it against `inputs` (see the
/// module documentation), and deletes what the interrupted run left unfinished.
pub fn reopen(dir: &Path, inputs: &RunInputs<'_>) -> Result<OpenedRun, RunFolderError> {
    let mut entries = Vec::new();
    let (journal, discarded) = reopen_with(dir, inputs, |e| entries.push(e.clone()))?;
    Ok(OpenedRun {
        journal,
        entries,
        discarded,
    })
}

/// [`reopen`] streaming the journaled attempts to `visit`, one at a time, instead of
/// collecting them (a campaign keeps only its tally of them). `visit` sees the
/// entries while the journal is read, before the checks: on an error, drop what it
/// gathered. Returns the journal and the unfinished recordings that were deleted.
pub fn reopen_with(
    dir: &Path,
    inputs: &RunInputs<'_>,
    mut visit: impl FnMut(&JournalEntry),
) -> Result<(Journal, Vec<String>), RunFolderError> {
    let mut kept = BTreeSet::new();
    let mut changed = None;
    let (journal, header, _) = Journal::reopen_with(dir, |e| {
        if changed.is_none() {
            let path = dir.join(&e.file);
            match sha256_file(&path) {
                Ok(sum) if sum == e.sha256 => {}
                _ => changed = Some(path),
            }
        }
        visit(&e);
        kept.insert(e.file);
    })?;
    if header.run != inputs.kind {
        return Err(RunFolderError::WrongKind {
            dir: dir.to_path_buf(),
            wanted: inputs.kind,
            found: header.run,
        });
    }
    let stored_path = dir.join(inputs.key.name);
    let stored = std::fs::read(&stored_path).map_err(io_err(&stored_path))?;
    if sha256_bytes(&stored) != header.plan_sha256 {
        return Err(RunFolderError::Inconsistent {
            dir: dir.to_path_buf(),
            kind: inputs.kind,
            file: inputs.key.name.to_string(),
        });
    }
    if stored != inputs.key.contents {
        return Err(RunFolderError::InputChanged {
            dir: dir.to_path_buf(),
            file: inputs.key.name.to_string(),
            stored: String::from_utf8_lossy(&stored).into_owned(),
            run: header.run,
            campaign: header.campaign,
        });
    }
    if let Some(path) = changed {
        return Err(RunFolderError::RecordingChanged(path));
    }
    let discarded = clear_unfinished_except(dir, &kept)?;
    Ok((journal, discarded))
}

/// Deletes what an interrupted run left of attempts that are not journaled:
/// `.mcap.partial` files and recordings finished but never journaled. Returns their
/// names, sorted.
pub fn clear_unfinished(
    dir: &Path,
    journaled: &[JournalEntry],
) -> Result<Vec<String>, RunFolderError> {
    let kept: BTreeSet<String> = journaled.iter().map(|e| e.file.clone()).collect();
    clear_unfinished_except(dir, &kept)
}

/// [`clear_unfinished`] keeping the recordings named in `kept`.
fn clear_unfinished_except(
    dir: &Path,
    kept: &BTreeSet<String>,
) -> Result<Vec<String>, RunFolderError> {
    let mut discarded = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io_err(dir))? {
        let entry = entry.map_err(io_err(dir))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let unfinished =
            name.ends_with(PARTIAL) || (name.ends_with(RECORDING) && !kept.contains(&name));
        if unfinished {
            let path = entry.path();
            std::fs::remove_file(&path).map_err(io_err(&path))?;
            discarded.push(name);
        }
    }
    discarded.sort();
    Ok(discarded)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::campaign::journal::{sha256_bytes, AttemptVerdict};
    use hopbench_recording::Outcome;

    const KEY: &str = "key.json";
    const OTHER: &str = "other.toml";

    #[test]
    fn a_full_disk_names_the_file_and_leaves_nothing_under_its_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("campaign.toml");
        // The disk fills after the first bytes, as a real write would fail.
        let e = write_synced_with(&path, b"name = \"x\"\n", |f, b| {
            f.write_all(&b[..4])?;
            Err(std::io::Error::from_raw_os_error(libc::ENOSPC))
        })
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            format!(
                "writing {}: No space left on device (os error 28)",
                path.display()
            )
        );
        assert!(!path.exists(), "no short file under the real name");
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            0,
            "temp removed"
        );
        // An earlier complete file stays whole.
        write_synced(&path, b"old").unwrap();
        assert!(
            write_synced_with(&path, b"new", |_, _| Err(std::io::ErrorKind::Other.into())).is_err()
        );
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    fn inputs<'a>(kind: RunKind, key: &'a [u8], others: &'a [StoredInput<'a>]) -> RunInputs<'a> {
        RunInputs {
            kind,
            campaign: (kind == RunKind::Campaign).then_some("c"),
            key: StoredInput {
                name: KEY,
                contents: key,
            },
            others,
        }
    }

    const OTHERS: &[StoredInput<'static>] = &[StoredInput {
        name: OTHER,
        contents: b"x = 1\n",
    }];

    /// Journals a recording `name` with `bytes` in `dir`.
    fn record(journal: &mut Journal, dir: &Path, name: &str, bytes: &[u8]) {
        std::fs::write(dir.join(name), bytes).unwrap();
        journal
            .append(&JournalEntry {
                id: name.trim_end_matches(RECORDING).into(),
                attempt: 1,
                file: name.into(),
                sha256: sha256_bytes(bytes),
                outcome: Outcome::Completed,
                verdict: AttemptVerdict::Pass,
                reason: None,
                settle_timeout: None,
            })
            .unwrap();
    }

    #[test]
    fn a_new_run_stores_its_inputs_and_refuses_a_used_folder() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("run");
        let i = inputs(RunKind::Campaign, b"{}", OTHERS);
        let opened = open(&out, &i, false).unwrap();
        assert!(opened.entries.is_empty() && opened.discarded.is_empty());
        assert_eq!(std::fs::read(out.join(KEY)).unwrap(), b"{}");
        assert_eq!(std::fs::read(out.join(OTHER)).unwrap(), b"x = 1\n");
        let header = Journal::read(&out.join(JOURNAL_FILE)).unwrap().header;
        assert_eq!(header, i.header());
        assert_eq!(header.plan_sha256, sha256_bytes(b"{}"));
        drop(opened);
        assert!(matches!(
            open(&out, &i, false),
            Err(RunFolderError::Journal(JournalError::Exists(_)))
        ));
        // A folder with recordings but no journal.
        let other = dir.path().join("other");
        std::fs::create_dir(&other).unwrap();
        std::fs::write(other.join("a.mcap.partial"), b"").unwrap();
        match open(&other, &i, false) {
            Err(e @ RunFolderError::Occupied(_)) => {
                assert!(e.to_string().contains("already holds recordings"), "{e}")
            }
            r => panic!("expected the folder to be refused, got {r:?}"),
        }
        assert!(!other.join(KEY).exists(), "nothing stored");
    }

    #[test]
    fn a_resume_keeps_the_journaled_recordings_and_deletes_the_unfinished() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        let i = inputs(RunKind::Traverse, b"{\"a\":1}", &[]);
        let mut opened = open(out, &i, false).unwrap();
        record(&mut opened.journal, out, "a.mcap", b"first");
        drop(opened);
        std::fs::write(out.join("b.mcap"), b"never journaled").unwrap();
        std::fs::write(out.join("c.mcap.partial"), b"torn").unwrap();
        std::fs::write(out.join("notes.txt"), b"kept").unwrap();
        let opened = open(out, &i, true).unwrap();
        assert_eq!(opened.entries.len(), 1);
        assert_eq!(opened.discarded, ["b.mcap", "c.mcap.partial"]);
        assert!(out.join("a.mcap").is_file() && out.join("notes.txt").is_file());
        assert!(!out.join("b.mcap").exists() && !out.join("c.mcap.partial").exists());
    }

    #[test]
    fn a_resume_refuses_another_kind_other_inputs_and_changed_recordings() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path();
        let i = inputs(RunKind::Campaign, b"{\"a\":1}", OTHERS);
        let mut opened = open(out, &i, false).unwrap();
        record(&mut opened.journal, out, "a.mcap", b"first");
        drop(opened);

        match open(out, &inputs(RunKind::Traverse, b"{\"a\":1}", &[]), true) {
            Err(e @ RunFolderError::WrongKind { .. }) => {
                let text = e.to_string();
                assert!(
                    text.contains("as a traverse: its journal belongs to a campaign"),
                    "{text}"
                );
            }
            r => panic!("expected the kind to be refused, got {r:?}"),
        }
        match open(out, &inputs(RunKind::Campaign, b"{\"a\":2}", OTHERS), true) {
            Err(e) => {
                assert!(
                    e.to_string()
                        .contains("the campaign there was started with another key.json"),
                    "{e}"
                );
                let RunFolderError::InputChanged {
                    file,
                    stored,
                    campaign,
                    ..
                } = e
                else {
                    panic!("expected changed inputs, got {e:?}")
                };
                assert_eq!((file.as_str(), stored.as_str()), (KEY, "{\"a\":1}"));
                assert_eq!(campaign.as_deref(), Some("c"));
            }
            Ok(_) => panic!("expected changed inputs"),
        }
        // A stored key input edited behind the journal's back.
        std::fs::write(out.join(KEY), b"{\"a\":2}").unwrap();
        match open(out, &inputs(RunKind::Campaign, b"{\"a\":2}", OTHERS), true) {
            Err(e @ RunFolderError::Inconsistent { .. }) => {
                assert!(e.to_string().contains("described in key.json"), "{e}")
            }
            r => panic!("expected an inconsistent folder, got {r:?}"),
        }
        std::fs::write(out.join(KEY), b"{\"a\":1}").unwrap();
        std::fs::write(out.join("a.mcap"), b"changed").unwrap();
        match open(out, &i, true) {
            Err(RunFolderError::RecordingChanged(p)) => assert_eq!(p, out.join("a.mcap")),
            r => panic!("expected a changed recording, got {r:?}"),
        }
        std::fs::remove_file(out.join("a.mcap")).unwrap();
        assert!(matches!(
            open(out, &i, true),
            Err(RunFolderError::RecordingChanged(_))
        ));
        // Nothing to resume.
        let empty = tempfile::tempdir().unwrap();
        assert!(matches!(
            open(empty.path(), &i, true),
            Err(RunFolderError::Journal(JournalError::Missing(_)))
        ));
    }

    #[test]
    fn journals_written_before_the_kind_resume_as_their_kind() {
        for (kind, name) in [
            (RunKind::Campaign, "quick"),
            (
                RunKind::Traverse,
                crate::campaign::journal::LEGACY_TRAVERSE_NAME,
            ),
        ] {
            let dir = tempfile::tempdir().unwrap();
            let out = dir.path();
            let key = b"{\"a\":1}";
            std::fs::write(out.join(KEY), key).unwrap();
            std::fs::write(
                out.join(JOURNAL_FILE),
                format!(
                    "{{\"kind\":\"campaign\",\"campaign\":\"{name}\",\"plan_sha256\":\"{}\",\
                     \"host_version\":\"0.1.0\"}}\n",
                    sha256_bytes(key)
                ),
            )
            .unwrap();
            let i = RunInputs {
                campaign: (kind == RunKind::Campaign).then_some(name),
                ..inputs(kind, key, &[])
            };
            let mut opened = open(out, &i, true).unwrap();
            record(&mut opened.journal, out, "a.mcap", b"first");
            drop(opened);
            assert_eq!(open(out, &i, true).unwrap().entries.len(), 1, "{kind}");
            let other = match kind {
                RunKind::Campaign => RunKind::Traverse,
                RunKind::Traverse => RunKind::Campaign,
            };
            assert!(
                matches!(
                    open(out, &inputs(other, key, &[]), true),
                    Err(RunFolderError::WrongKind { found, .. }) if found == kind
                ),
                "{kind}"
            );
        }
    }
}
