//! Chunks compressed as LZ4 frames (the recorder's default): the reader parses the
//! frame itself and decompresses its blocks in place, so a damaged frame, with or
//! without a chunk CRC, must still be reported and its chunk excluded.

use hopbench_recording::reader::{read_recording, ReadStats};
use hopbench_recording::synthetic::{write_recording_with, SyntheticExperiment};
use hopbench_recording::writer::ChunkCompression;

mod common;

/// An lz4 recording in small chunks and its telemetry sample count.
fn lz4_recording() -> (Vec<u8>, u64) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lz4.mcap");
    let exps: Vec<_> = (0..4)
        .map(|k| SyntheticExperiment::new(&format!("e{k}"), 10.0, 40.0, 240.0, 0.2))
        .collect();
    let samples =
        write_recording_with(&path, &exps, 256 * 1024, ChunkCompression::Lz4 { level: 0 }).unwrap();
    (std::fs::read(&path).unwrap(), samples)
}

fn read(bytes: &[u8]) -> ReadStats {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("read.mcap");
    std::fs::write(&path, bytes).unwrap();
    read_recording(&path, |_| {}).unwrap()
}

/// Offsets of the chunk records (opcode 0x06) of an MCAP file.
fn chunks(bytes: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if bytes[pos] == 0x06 {
            out.push((pos, 9 + len));
        }
        if bytes[pos] == 0x0f {
            break;
        }
        pos += 9 + len;
    }
    out
}

/// Record header, start and end times, uncompressed size: then the chunk CRC.
const CRC_AT: usize = 9 + 24;
/// ... the CRC, the compression name "lz4" and the compressed size: then the frame.
const FRAME_AT: usize = CRC_AT + 4 + 4 + 3 + 8;

#[test]
fn an_lz4_recording_reads_whole_with_or_without_chunk_crcs() {
    let (mut bytes, samples) = lz4_recording();
    let list = chunks(&bytes);
    assert!(list.len() > 3, "{} chunks", list.len());
    assert_eq!(&bytes[list[0].0 + CRC_AT + 8..][..3], b"lz4");
    // Frames of linked blocks with a content checksum, several blocks to a chunk.
    let flags = bytes[list[0].0 + FRAME_AT + 4];
    assert_eq!(flags & 0x20, 0, "linked blocks");
    assert_ne!(flags & 0x04, 0, "content checksum");
    let uncompressed = u64::from_le_bytes(bytes[list[0].0 + 25..][..8].try_into().unwrap());
    let block_size = 1u64 << (8 + 2 * ((bytes[list[0].0 + FRAME_AT + 5] >> 4) & 7));
    assert!(
        uncompressed > block_size,
        "{uncompressed} bytes, blocks of {block_size}"
    );
    let stats = read(&bytes);
    assert_eq!(stats.telemetry_samples, samples);
    assert!(stats.excluded_chunks.is_empty(), "{stats:?}");
    // Without chunk CRCs the frame's own checksums are checked instead.
    for &(at, _) in &list {
        bytes[at + CRC_AT..at + CRC_AT + 4].fill(0);
    }
    let stats = read(&bytes);
    assert_eq!(stats.telemetry_samples, samples);
    assert!(stats.excluded_chunks.is_empty(), "{stats:?}");
}

#[test]
fn a_damaged_lz4_frame_header_is_reported_and_its_chunk_excluded() {
    let (good, samples) = lz4_recording();
    let list = chunks(&good);
    let (at, _) = list[1];
    // The frame magic, then the frame flags (its header checksum no longer matches).
    for offset in [0, 4] {
        let mut bytes = good.clone();
        bytes[at + FRAME_AT + offset] ^= 0x01;
        let stats = read(&bytes);
        assert_eq!(stats.excluded_chunks.len(), 1, "{stats:?}");
        let excluded = &stats.excluded_chunks[0];
        assert_eq!(excluded.offset, at as u64);
        assert!(
            excluded.error.contains("lz4 chunk does not decompress"),
            "{}",
            excluded.error
        );
        assert!(stats.telemetry_samples < samples);
    }
}

#[test]
fn a_flipped_byte_in_any_lz4_frame_excludes_its_chunk_with_or_without_a_crc() {
    let (good, samples) = lz4_recording();
    for zero_crc in [false, true] {
        for &(at, len) in &chunks(&good) {
            let mut bytes = good.clone();
            if zero_crc {
                bytes[at + CRC_AT..at + CRC_AT + 4].fill(0);
            }
            // Inside the blocks, past the frame header.
            bytes[at + len - len / 3] ^= 0x10;
            let stats = read(&bytes);
            assert_eq!(
                stats.excluded_chunks.len(),
                1,
                "crc zeroed {zero_crc}: {stats:?}"
            );
            assert_eq!(stats.excluded_chunks[0].offset, at as u64);
            assert!(stats.telemetry_samples < samples);
            if zero_crc {
                // No chunk CRC: the frame's checksums or its decoding caught it.
                assert!(
                    stats.excluded_chunks[0].error.contains("lz4"),
                    "{}",
                    stats.excluded_chunks[0].error
                );
            }
        }
    }
}

#[test]
fn the_frame_content_checksum_is_checked_only_when_the_chunk_has_no_crc() {
    let (good, samples) = lz4_recording();
    let (at, len) = chunks(&good)[1];
    // The frame's last 4 bytes: its content checksum.
    let mut bytes = good.clone();
    bytes[at + len - 1] ^= 0x01;
    // The chunk CRC, checked over the same decompressed bytes, finds them intact.
    let stats = read(&bytes);
    assert_eq!(stats.telemetry_samples, samples);
    assert!(stats.excluded_chunks.is_empty(), "{stats:?}");
    // Without it, the frame's checksum is checked and the chunk excluded.
    bytes[at + CRC_AT..at + CRC_AT + 4].fill(0);
    let stats = read(&bytes);
    assert_eq!(stats.excluded_chunks.len(), 1, "{stats:?}");
    assert!(
        stats.excluded_chunks[0]
            .error
            .contains("lz4 content checksum mismatch"),
        "{}",
        stats.excluded_chunks[0].error
    );
}

#[test]
fn a_huge_declared_size_of_an_lz4_chunk_allocates_nothing_of_it() {
    let (good, _) = lz4_recording();
    let (at, _) = chunks(&good)[1];
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("huge.mcap");
    // 200 MiB declared (under the reader's limit), a few KiB of compressed data.
    let mut bytes = good.clone();
    bytes[at + 25..at + 33].copy_from_slice(&(200u64 << 20).to_le_bytes());
    std::fs::write(&path, &bytes).unwrap();
    common::reset_largest();
    let stats = read_recording(&path, |_| {}).unwrap();
    let largest = common::largest();
    assert_eq!(stats.excluded_chunks.len(), 1, "{stats:?}");
    assert_eq!(stats.excluded_chunks[0].offset, at as u64);
    assert!(
        stats.excluded_chunks[0]
            .error
            .contains("declares 209715200"),
        "{}",
        stats.excluded_chunks[0].error
    );
    assert!(
        largest < 8 * good.len().max(1 << 20),
        "{largest} bytes at once"
    );
}
