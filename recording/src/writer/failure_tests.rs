//! The recorder's failure paths: a `finish()` whose sync or rename fails reports it
//! and leaves no file under the final name, and a recorder dropped unfinished leaves
//! a `.partial` the crate's reader reads back. Each failure holds for every user,
//! root included: no permission bits are involved.
use std::path::Path;

use super::tests::{info, sample};
use super::*;
use crate::reader::{read_recording, RecordItem};
use crate::EventKindRecord;
use hopbench_protocol::Phase;

/// A recorder at `path` holding samples `0..n`.
fn recorder_with(path: &Path, n: u32) -> Recorder {
    let mut r = Recorder::create(path, &info()).unwrap();
    for i in 0..n {
        r.telemetry(&sample(i)).unwrap();
    }
    r
}

/// The telemetry indices and the number of events in a recording, and whether the
/// reader reached its end.
fn read_back(path: &Path) -> (Vec<u32>, usize, bool) {
    let mut indices = Vec::new();
    let mut events = 0;
    let stats = read_recording(path, |item| match item {
        RecordItem::Telemetry(t) => indices.push(t.index),
        RecordItem::Event(_) => events += 1,
        _ => {}
    })
    .unwrap();
    (indices, events, stats.truncation.is_none())
}

#[test]
fn a_failed_rename_onto_a_directory_is_an_error_and_keeps_the_partial() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.mcap");
    let r = recorder_with(&path, 100);
    // Someone put a folder where the recording should go.
    std::fs::create_dir(&path).unwrap();
    std::fs::write(path.join("keep"), b"kept").unwrap();
    let e = r.finish().unwrap_err();
    match &e {
        RecorderError::Io { path: p, .. } => assert_eq!(p, &path, "{e}"),
        other => panic!("{other:?}"),
    }
    assert!(path.is_dir(), "the folder is left alone");
    assert_eq!(std::fs::read(path.join("keep")).unwrap(), b"kept");
    // The file was complete before the rename: all of it reads back.
    let (indices, _, complete) = read_back(&partial_path(&path));
    assert_eq!(indices, (0..100).collect::<Vec<_>>());
    assert!(complete);
}

#[test]
fn a_folder_removed_before_finish_is_an_error_naming_the_recording() {
    let dir = tempfile::tempdir().unwrap();
    let sub = dir.path().join("run");
    let path = sub.join("x.mcap");
    let r = recorder_with(&path, 10);
    std::fs::remove_dir_all(&sub).unwrap();
    let e = r.finish().unwrap_err();
    match &e {
        RecorderError::Io { path: p, source } => {
            assert_eq!(p, &path);
            assert_eq!(source.kind(), std::io::ErrorKind::NotFound, "{e}");
        }
        other => panic!("{other:?}"),
    }
    assert!(e.to_string().contains("x.mcap"), "{e}");
    assert!(!path.exists() && !sub.exists(), "nothing was recreated");
}

#[test]
fn a_failed_sync_is_an_error_and_nothing_is_renamed() {
    // No file system at hand fails an fsync for every user, so the failure is
    // injected where finish() syncs the file.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.mcap");
    let r = recorder_with(&path, 10);
    let e = r
        .finish_syncing(
            |_| Err(std::io::Error::other("injected sync failure")),
            RenameSync::Now,
        )
        .unwrap_err();
    match &e {
        RecorderError::Io { path: p, source } => {
            assert_eq!(p, &partial_path(&path), "the error names the file synced");
            assert_eq!(source.to_string(), "injected sync failure");
        }
        other => panic!("{other:?}"),
    }
    assert!(
        !path.exists(),
        "an unsynced file never takes the final name"
    );
    // What was written is still there under the .partial name.
    let (indices, _, _) = read_back(&partial_path(&path));
    assert_eq!(indices, (0..10).collect::<Vec<_>>());
}

#[test]
fn a_recorder_dropped_unfinished_leaves_a_readable_partial_with_everything_written() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.mcap");
    let mut r = recorder_with(&path, 500);
    r.flush().unwrap();
    // Written after the last explicit flush: still in the open chunk when dropped.
    for i in 500..800 {
        r.telemetry(&sample(i)).unwrap();
    }
    r.event(&EventRecord {
        index: 799,
        time_us: 799 * 500,
        kind: EventKindRecord::PhaseChange {
            from: Phase::Hold,
            to: Phase::Brake,
        },
    })
    .unwrap();
    drop(r);
    assert!(
        !path.exists(),
        "an unfinished recording keeps its .partial name"
    );
    let partial = partial_path(&path);
    assert!(partial.exists());
    let (indices, events, _) = read_back(&partial);
    assert_eq!(indices, (0..800).collect::<Vec<_>>());
    assert_eq!(events, 1);
}

#[test]
fn a_recorder_dropped_by_a_panic_leaves_a_readable_partial() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.mcap");
    let p = path.clone();
    let unwound = std::panic::catch_unwind(move || {
        let _r = recorder_with(&p, 50);
        panic!("an error unwinds past the recorder");
    });
    assert!(unwound.is_err());
    let (indices, _, _) = read_back(&partial_path(&path));
    assert_eq!(indices, (0..50).collect::<Vec<_>>());
}
