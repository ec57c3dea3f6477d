//! The metadata records of a recording: what it says about itself.
//!
//! [`read_run_metadata`] returns the string pairs of the [`METADATA_RUN`] record as
//! written, unknown keys included, so a reader of an older or newer recording takes
//! what it knows and leaves the rest: [`RunLabels`] picks the keys that name the
//! controller (`controller_kind`, `controller_gains`, and the older `controller`
//! gains), each optional. Chunks are skipped unread; only file-level records are
//! parsed, and reading stops at the first `hopbench.run` record or the data end.
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, ErrorKind, Read};
use std::path::Path;

use mcap::records::{op, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::reader::ReadError;
use crate::METADATA_RUN;

/// Metadata key naming the controller kind (e.g. `integral`), when recorded.
pub const KEY_CONTROLLER_KIND: &str = "controller_kind";
/// Metadata key holding the controller's gains, when recorded.
pub const KEY_CONTROLLER_GAINS: &str = "controller_gains";
/// Metadata key of the gains as every recording has written them
/// ([`crate::RunMetadata::controller`]).
pub const KEY_CONTROLLER: &str = "controller";

/// Reads the [`METADATA_RUN`] record of `path`: `None` when the file has none (a
/// recording of another tool, or one whose start was lost).
///
/// Errors: the file cannot be opened or read, or is not an MCAP file.
pub fn read_run_metadata(path: &Path) -> Result<Option<BTreeMap<String, String>>, ReadError> {
    let io = |source| ReadError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    let mut source = BufReader::new(file);
    let mut magic = [0u8; 8];
    if let Err(e) = source.read_exact(&mut magic) {
        return match e.kind() {
            ErrorKind::UnexpectedEof => Err(ReadError::NotMcap {
                path: path.to_path_buf(),
            }),
            _ => Err(io(e)),
        };
    }
    if magic[..] != *mcap::MAGIC {
        return Err(ReadError::NotMcap {
            path: path.to_path_buf(),
        });
    }
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true)
            .with_emit_chunks(true)
            .with_record_length_limit(usize::try_from(len).unwrap_or(usize::MAX)),
    );
    loop {
        match reader.next_event() {
            // The end of the file, or a damaged record: no (further) metadata.
            None | Some(Err(_)) => return Ok(None),
            Some(Ok(LinearReadEvent::ReadRequest(need))) => {
                let buf = reader.insert(need);
                let n = loop {
                    match source.read(buf) {
                        Ok(n) => break n,
                        Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                        Err(e) => return Err(io(e)),
                    }
                };
                reader.notify_read(n);
            }
            Some(Ok(LinearReadEvent::Record { opcode, data })) => match opcode {
                op::METADATA => {
                    if let Ok(Record::Metadata(m)) = mcap::parse_record(opcode, data) {
                        if m.name == METADATA_RUN {
                            return Ok(Some(m.metadata));
                        }
                    }
                }
                op::DATA_END => return Ok(None),
                _ => {}
            },
        }
    }
}

/// What a recording's run metadata says about the controller that flew it; every
/// field is optional (older recordings lack the kind and the newer gains key).
#[derive(Debug, Clone, PartialEq, Eq, Default, serde::Serialize)]
pub struct RunLabels {
    /// The controller kind ([`KEY_CONTROLLER_KIND`]).
    pub controller_kind: Option<String>,
    /// The controller's gains ([`KEY_CONTROLLER_GAINS`], else [`KEY_CONTROLLER`]), as
    /// written.
    pub controller_gains: Option<String>,
}

impl RunLabels {
    /// The labels in `run` (a [`read_run_metadata`] result); empty values count as
    /// absent.
    pub fn from_run(run: &BTreeMap<String, String>) -> RunLabels {
        let get = |k: &str| run.get(k).filter(|v| !v.trim().is_empty()).cloned();
        RunLabels {
            controller_kind: get(KEY_CONTROLLER_KIND),
            controller_gains: get(KEY_CONTROLLER_GAINS).or_else(|| get(KEY_CONTROLLER)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{write_recording, write_recording_with_run, SyntheticExperiment};

    fn exp() -> Vec<SyntheticExperiment> {
        vec![SyntheticExperiment::new("a", 0.0, 5.0, 60.0, 0.05)]
    }

    #[test]
    fn the_run_record_is_read_with_keys_it_does_not_know() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.mcap");
        let run = BTreeMap::from([
            ("controller_kind".to_string(), "integral".to_string()),
            ("controller_gains".to_string(), "{\"k1\":1}".to_string()),
            ("controller".to_string(), "{\"k1\":2}".to_string()),
            ("a_later_key".to_string(), "x".to_string()),
        ]);
        write_recording_with_run(&path, &exp(), 64 * 1024, Some(&run)).unwrap();
        let read = read_run_metadata(&path).unwrap().unwrap();
        assert_eq!(read, run);
        let labels = RunLabels::from_run(&read);
        assert_eq!(labels.controller_kind.as_deref(), Some("integral"));
        assert_eq!(labels.controller_gains.as_deref(), Some("{\"k1\":1}"));
    }

    #[test]
    fn labels_fall_back_to_the_older_gains_key_and_tolerate_absence() {
        let old = BTreeMap::from([("controller".to_string(), "{\"k1\":2}".to_string())]);
        let labels = RunLabels::from_run(&old);
        assert_eq!(labels.controller_kind, None);
        assert_eq!(labels.controller_gains.as_deref(), Some("{\"k1\":2}"));
        assert_eq!(RunLabels::from_run(&BTreeMap::new()), RunLabels::default());
    }

    #[test]
    fn the_sample_recording_names_its_gains_but_no_kind() {
        let path = Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../recordings/brake-s+15-d100.mcap"
        ));
        let run = read_run_metadata(path).unwrap().expect("a run record");
        let labels = RunLabels::from_run(&run);
        assert_eq!(labels.controller_kind, None);
        assert!(
            labels.controller_gains.as_deref().unwrap().contains("k1"),
            "{labels:?}"
        );
    }

    #[test]
    fn no_run_record_and_not_mcap_are_told_apart() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.mcap");
        write_recording(&path, &exp(), 64 * 1024).unwrap();
        assert_eq!(read_run_metadata(&path).unwrap(), None);
        let text = dir.path().join("t.mcap");
        std::fs::write(&text, "hello").unwrap();
        assert!(matches!(
            read_run_metadata(&text),
            Err(ReadError::NotMcap { .. })
        ));
    }
}
