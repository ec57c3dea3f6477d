//! Replay of damaged and foreign recordings: excluded chunks, unreadable files in a
//! folder, an MCAP file without experiments.
use std::collections::BTreeMap;
use std::path::PathBuf;

use super::*;
use hopbench_recording::synthetic::{write_recording, SyntheticExperiment};

fn opts() -> ReplayOptions {
    ReplayOptions {
        threads: Some(1),
        ..ReplayOptions::default()
    }
}

/// A one-experiment recording in small chunks (about 25 samples each).
fn small_chunks(dir: &Path, name: &str) -> PathBuf {
    let path = dir.join(name);
    let e = SyntheticExperiment::new("e1", 20.0, 50.0, 256.67, 0.80);
    write_recording(&path, &[e], 4 * 1024).expect("synthetic recording");
    path
}

/// The offsets and lengths of the chunk records (opcode 0x06) of a recording.
fn chunks(bytes: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() && bytes[pos] != 0x0f {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if bytes[pos] == 0x06 {
            out.push((pos, 9 + len));
        }
        pos += 9 + len;
    }
    out
}

#[test]
fn a_bad_chunk_in_the_brake_window_makes_the_experiment_invalid_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let good = small_chunks(dir.path(), "good.mcap");
    let r = score_paths(std::slice::from_ref(&good), &opts()).unwrap();
    assert!(r.experiments[0].verdict.is_pass(), "{:?}", r.experiments[0]);
    let bytes = std::fs::read(&good).unwrap();
    let chunks = chunks(&bytes);
    assert!(chunks.len() > 20, "{} chunks", chunks.len());
    // Hold 200 samples, brake 1600, tail 100: the middle chunk is inside the brake.
    let (at, len) = chunks[chunks.len() / 2];
    let mut bad = bytes.clone();
    bad[at + len - 20] ^= 0x04;
    let path = dir.path().join("bad.mcap");
    std::fs::write(&path, &bad).unwrap();
    let r = score_paths(&[path], &opts()).unwrap();
    let stats = &r.files[0].stats;
    assert_eq!(stats.excluded_chunks.len(), 1, "{stats:?}");
    let e = &r.experiments[0];
    assert_eq!(e.verdict, Verdict::Invalid, "{e:?}");
    let why = e.reason.as_deref().unwrap();
    assert!(why.contains("samples lost in the brake window"), "{why}");
    assert!(
        why.contains(&format!("chunk at byte {at} excluded")),
        "{why}"
    );
    let notes = r.file_notes().join("\n");
    assert!(
        notes.contains(&format!("chunk at byte {at} excluded")),
        "{notes}"
    );
}

#[test]
fn a_bad_chunk_in_the_hold_is_a_note_not_a_loss_of_the_brake() {
    let dir = tempfile::tempdir().unwrap();
    let good = small_chunks(dir.path(), "good.mcap");
    let bytes = std::fs::read(&good).unwrap();
    let chunks = chunks(&bytes);
    // The second chunk: hold samples, well before the brake (the first holds the
    // channel records).
    let (at, len) = chunks[1];
    let mut bad = bytes.clone();
    bad[at + len - 20] ^= 0x04;
    let path = dir.path().join("bad.mcap");
    std::fs::write(&path, &bad).unwrap();
    let r = score_paths(&[path], &opts()).unwrap();
    let e = &r.experiments[0];
    assert!(e.verdict.is_pass(), "{e:?}");
    let why = e.reason.as_deref().unwrap();
    assert!(
        why.contains(&format!("chunk at byte {at} excluded")),
        "{why}"
    );
    assert!(why.contains("events may be missing"), "{why}");
}

#[test]
fn a_folder_with_unreadable_files_scores_the_readable_ones_and_names_the_others() {
    let dir = tempfile::tempdir().unwrap();
    let good = small_chunks(dir.path(), "a-good.mcap");
    let empty = dir.path().join("b-empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    let text = dir.path().join("c-text.mcap");
    std::fs::write(&text, b"not a recording").unwrap();
    let r = score_paths(&[dir.path().to_path_buf()], &opts()).unwrap();
    assert_eq!(r.files.len(), 1);
    assert_eq!(r.files[0].stats.path, good);
    assert_eq!(r.experiments.len(), 1);
    assert!(r.experiments[0].verdict.is_pass());
    let names: Vec<_> = r.unreadable.iter().map(|u| u.path.clone()).collect();
    assert_eq!(names, [empty.clone(), text.clone()]);
    for u in &r.unreadable {
        assert!(u.error.contains("is not an MCAP file"), "{u:?}");
    }
    let table = r.render_table();
    assert!(
        table.contains(&format!("{}: not read", empty.display())),
        "{table}"
    );
    assert!(
        table.contains(&format!("{}: not read", text.display())),
        "{table}"
    );
    let json = r.to_json();
    assert_eq!(json["unreadable"].as_array().unwrap().len(), 2);
}

#[test]
fn an_mcap_file_of_another_tool_is_reported_as_holding_no_experiment() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("camera.mcap");
    let mut w = mcap::WriteOptions::new()
        .create(std::io::BufWriter::new(
            std::fs::File::create(&path).unwrap(),
        ))
        .unwrap();
    let schema = w.add_schema("Image", "jsonschema", b"{}").unwrap();
    let ch = w
        .add_channel(schema, "/camera/image", "json", &BTreeMap::new())
        .unwrap();
    for k in 0..10u32 {
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ch,
                sequence: k,
                log_time: u64::from(k),
                publish_time: u64::from(k),
            },
            br#"{"w":640}"#,
        )
        .unwrap();
    }
    w.finish().unwrap();
    drop(w);
    let r = score_paths(std::slice::from_ref(&path), &opts()).unwrap();
    assert!(r.experiments.is_empty() && r.unreadable.is_empty());
    assert_eq!(r.files[0].experiments_read, 0);
    assert_eq!(r.files[0].stats.other_messages, 10);
    let notes = r.file_notes().join("\n");
    assert!(
        notes.contains(&format!("{}: no experiment in this file", path.display())),
        "{notes}"
    );
}
