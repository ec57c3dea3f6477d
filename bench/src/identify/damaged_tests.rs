//! Identification on damaged recordings: what the fit spans is named.
use super::Series;
use hopbench_recording::synthetic::{write_recording, SyntheticExperiment};

fn recording(dir: &std::path::Path) -> (std::path::PathBuf, Vec<u8>) {
    let path = dir.join("good.mcap");
    let e = SyntheticExperiment::new("e1", 10.0, 40.0, 240.0, 0.5);
    write_recording(&path, &[e], 4 * 1024).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    (path, bytes)
}

#[test]
fn a_whole_recording_has_no_damage() {
    let dir = tempfile::tempdir().unwrap();
    let (path, _) = recording(dir.path());
    let s = Series::read(&path).unwrap();
    assert!(s.damage.is_empty(), "{:?}", s.damage);
}

#[test]
fn a_cut_recording_names_where_the_fit_stops() {
    let dir = tempfile::tempdir().unwrap();
    let (_, bytes) = recording(dir.path());
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let s = Series::read(&cut).unwrap();
    assert_eq!(s.damage.len(), 1, "{:?}", s.damage);
    assert!(s.damage[0].starts_with("truncated"), "{:?}", s.damage);
}

#[test]
fn a_bad_chunk_is_named_as_a_gap_the_fit_spans() {
    let dir = tempfile::tempdir().unwrap();
    let (path, bytes) = recording(dir.path());
    let whole = Series::read(&path).unwrap();
    // The chunk records (opcode 0x06) of the file; damage one in the middle.
    let mut chunks = Vec::new();
    let mut pos = 8;
    while bytes[pos] != 0x0f {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if bytes[pos] == 0x06 {
            chunks.push((pos, 9 + len));
        }
        pos += 9 + len;
    }
    let (at, len) = chunks[chunks.len() / 2];
    let mut bad = bytes.clone();
    bad[at + len - 10] ^= 0x01;
    let path = dir.path().join("bad.mcap");
    std::fs::write(&path, &bad).unwrap();
    let s = Series::read(&path).unwrap();
    assert!(s.len() < whole.len());
    assert_eq!(s.damage.len(), 1, "{:?}", s.damage);
    assert!(
        s.damage[0].contains(&format!("fitted across a gap: chunk at byte {at} excluded")),
        "{:?}",
        s.damage
    );
}
