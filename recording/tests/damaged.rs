//! Damaged recordings: flipped bits, cuts and splices. The reader must return an
//! outcome for every input (never panic or abort), allocate no more than the file
//! could hold, and never use a message from a chunk that failed its checks.
use std::path::Path;

use hopbench_recording::reader::{read_recording, ReadStats, RecordItem};
use hopbench_recording::synthetic::{write_recording, SyntheticExperiment};
use proptest::prelude::*;

mod common;

/// Uncompressed chunk size of the base recording: small, so it has many chunks.
const CHUNK: u64 = 8 * 1024;

/// The base recording: three short experiments, many small zstd chunks.
fn base() -> &'static (Vec<u8>, u64) {
    static BASE: std::sync::OnceLock<(Vec<u8>, u64)> = std::sync::OnceLock::new();
    BASE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("base.mcap");
        let exps: Vec<_> = (0..3)
            .map(|k| SyntheticExperiment::new(&format!("e{k}"), 10.0, 40.0, 240.0, 0.2))
            .collect();
        let samples = write_recording(&path, &exps, CHUNK).unwrap();
        (std::fs::read(&path).unwrap(), samples)
    })
}

/// What reading one damaged file gave.
struct Outcome {
    result: Result<ReadStats, String>,
    telemetry_seen: u64,
    largest_alloc: usize,
}

fn read_bytes(bytes: &[u8]) -> Outcome {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("damaged.mcap");
    std::fs::write(&path, bytes).unwrap();
    read_path(&path)
}

fn read_path(path: &Path) -> Outcome {
    common::reset_largest();
    let mut telemetry_seen = 0u64;
    let result = read_recording(path, |item| {
        if let RecordItem::Telemetry(_) = item {
            telemetry_seen += 1;
        }
    })
    .map_err(|e| e.to_string());
    Outcome {
        result,
        telemetry_seen,
        largest_alloc: common::largest(),
    }
}

/// The most one allocation may take for a file of `len` bytes: the read buffer, a
/// record as long as the file (twice, for a growing buffer) or a decompressed chunk of
/// the base recording's size (twice).
fn allocation_bound(len: usize) -> usize {
    (2 * len).max(256 * 1024) + 4 * CHUNK as usize
}

/// Checks what every outcome must satisfy, whatever the damage.
fn check(bytes: &[u8], o: &Outcome) -> Result<(), TestCaseError> {
    prop_assert!(
        o.largest_alloc <= allocation_bound(bytes.len()),
        "one allocation of {} bytes for a file of {}",
        o.largest_alloc,
        bytes.len()
    );
    if let Ok(stats) = &o.result {
        prop_assert_eq!(stats.file_bytes, bytes.len() as u64);
        prop_assert_eq!(stats.telemetry_samples, o.telemetry_seen);
        if let Some(t) = &stats.truncation {
            prop_assert!(t.last_good_offset <= bytes.len() as u64);
            prop_assert_eq!(t.last_good_offset + t.skipped_bytes, bytes.len() as u64);
        }
    }
    Ok(())
}

/// One way of damaging a recording.
#[derive(Debug, Clone)]
enum Damage {
    /// Flip bit `bit` of the byte at this fraction of the file.
    Flip { at: f64, bit: u8 },
    /// Cut the file at this fraction.
    Truncate { at: f64 },
    /// Copy `len` bytes from one fraction of the file over another.
    Splice { from: f64, to: f64, len: usize },
    /// Insert `len` bytes from one fraction of the file at another.
    Insert { from: f64, to: f64, len: usize },
}

fn damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        (0.0..1.0f64, 0u8..8).prop_map(|(at, bit)| Damage::Flip { at, bit }),
        (0.0..1.0f64).prop_map(|at| Damage::Truncate { at }),
        (0.0..1.0f64, 0.0..1.0f64, 1usize..5000).prop_map(|(from, to, len)| Damage::Splice {
            from,
            to,
            len
        }),
        (0.0..1.0f64, 0.0..1.0f64, 1usize..5000).prop_map(|(from, to, len)| Damage::Insert {
            from,
            to,
            len
        }),
    ]
}

fn apply(bytes: &mut Vec<u8>, d: &Damage) {
    let pos = |f: f64, len: usize| ((f * len as f64) as usize).min(len.saturating_sub(1));
    let n = bytes.len();
    if n == 0 {
        return;
    }
    match *d {
        Damage::Flip { at, bit } => bytes[pos(at, n)] ^= 1 << bit,
        Damage::Truncate { at } => bytes.truncate(pos(at, n)),
        Damage::Splice { from, to, len } => {
            let (a, b) = (pos(from, n), pos(to, n));
            let len = len.min(n - a).min(n - b);
            let piece = bytes[a..a + len].to_vec();
            bytes[b..b + len].copy_from_slice(&piece);
        }
        Damage::Insert { from, to, len } => {
            let (a, b) = (pos(from, n), pos(to, n));
            let len = len.min(n - a);
            let piece = bytes[a..a + len].to_vec();
            bytes.splice(b..b, piece);
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    #[test]
    fn every_damaged_recording_gets_an_outcome(damages in prop::collection::vec(damage(), 1..4)) {
        let (good, _) = base();
        let mut bytes = good.clone();
        for d in &damages {
            apply(&mut bytes, d);
        }
        let o = read_bytes(&bytes);
        check(&bytes, &o)?;
    }
}

#[test]
fn the_undamaged_base_reads_whole() {
    let (good, samples) = base();
    let o = read_bytes(good);
    let stats = o.result.unwrap();
    assert_eq!(stats.telemetry_samples, *samples);
    assert!(stats.truncation.is_none() && stats.excluded_chunks.is_empty());
    assert!(o.largest_alloc <= allocation_bound(good.len()));
}

/// The byte offsets of the base recording's chunk records (opcode 0x06), found by
/// walking its file-level records.
fn chunk_offsets(bytes: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if bytes[pos] == 0x06 {
            out.push((pos, 9 + len));
        }
        if bytes[pos] == 0x0f {
            break; // data end
        }
        pos += 9 + len;
    }
    out
}

#[test]
fn a_flip_inside_any_chunk_excludes_that_chunk_and_only_it() {
    let (good, samples) = base();
    let chunks = chunk_offsets(good);
    assert!(chunks.len() > 10, "{} chunks", chunks.len());
    for (k, &(at, len)) in chunks.iter().enumerate() {
        // A byte in the compressed data, past the chunk header.
        let mut bytes = good.clone();
        bytes[at + len - len / 3] ^= 0x10;
        let o = read_bytes(&bytes);
        check(&bytes, &o).unwrap();
        let stats = o
            .result
            .expect("a recording with one bad chunk still reads");
        assert_eq!(stats.excluded_chunks.len(), 1, "chunk {k}: {stats:?}");
        let excluded = &stats.excluded_chunks[0];
        assert_eq!(excluded.offset, at as u64, "chunk {k}");
        assert!(stats.truncation.is_none(), "chunk {k}: {stats:?}");
        // Nothing of the bad chunk was used, everything else was; when the chunk
        // could be counted, the counts add up.
        assert!(stats.telemetry_samples < *samples, "chunk {k}");
        if let Some(t) = excluded.telemetry_samples {
            assert_eq!(stats.telemetry_samples + t, *samples, "chunk {k}");
        }
    }
}

#[test]
fn a_huge_length_in_a_chunk_header_allocates_nothing_of_it() {
    let (good, _) = base();
    let chunks = chunk_offsets(good);
    let (at, _) = chunks[chunks.len() / 2];
    // The uncompressed size: 9 bytes of record header, then start and end times.
    let field = at + 9 + 16;
    for value in [u64::MAX, 1 << 62, 4_189_022_149_637_861_419, (1 << 32) + 7] {
        let mut bytes = good.clone();
        bytes[field..field + 8].copy_from_slice(&value.to_le_bytes());
        let o = read_bytes(&bytes);
        check(&bytes, &o).unwrap();
        let stats = o.result.unwrap();
        assert_eq!(stats.excluded_chunks.len(), 1, "{value}");
        assert_eq!(stats.excluded_chunks[0].offset, at as u64);
    }
    // A record length at file level: the chunk record's own length.
    let mut bytes = good.clone();
    bytes[at + 1..at + 9].copy_from_slice(&4_189_022_149_637_861_419u64.to_le_bytes());
    let o = read_bytes(&bytes);
    check(&bytes, &o).unwrap();
    let t = o.result.unwrap().truncation.expect("reading stops there");
    assert_eq!(t.last_good_offset, at as u64);
}

#[test]
fn reading_from_memory_gives_what_reading_the_file_gives() {
    let (good, _) = base();
    let mut bytes = good.clone();
    let chunks = chunk_offsets(good);
    let (at, len) = chunks[3];
    bytes[at + len / 2] ^= 0x40;
    bytes.truncate(bytes.len() * 4 / 5);
    let from_file = read_bytes(&bytes).result.unwrap();
    let from_memory = hopbench_recording::reader::read_recording_bytes(&bytes, |_| {}).unwrap();
    assert_eq!(from_memory.path, Path::new("<memory>"));
    assert_eq!(
        ReadStats {
            path: from_file.path.clone(),
            ..from_memory
        },
        from_file
    );
    let e = hopbench_recording::reader::read_recording_bytes(b"not mcap", |_| {}).unwrap_err();
    assert!(e.to_string().contains("is not an MCAP file"), "{e}");
}
