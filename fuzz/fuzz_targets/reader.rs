//! Feeds arbitrary bytes, as a recording, to the streaming recording reader and checks
//! its invariants:
//! - it never panics or aborts (no length read from the input allocates more than the
//!   input could hold; an abort on a huge allocation is a crash here);
//! - it returns an outcome for every input: statistics or an error naming what was
//!   wrong;
//! - the statistics are consistent: the file size is the input's, a truncation's last
//!   good offset and skipped bytes add up to it, the telemetry samples counted are the
//!   ones handed out, and excluded chunks lie inside the input, in file order.
//!
//! Inputs that do not start with the MCAP magic get it prepended, so that the fuzzer
//! spends its time inside the format; the sample recording in `recordings/` is a good
//! seed: `cargo +nightly fuzz run reader corpus/reader ../recordings`.
#![no_main]

use hopbench_recording::reader::{read_recording_bytes, RecordItem};
use libfuzzer_sys::fuzz_target;

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

fuzz_target!(|data: &[u8]| {
    let owned;
    let bytes = if data.starts_with(MAGIC) {
        data
    } else {
        owned = [&MAGIC[..], data].concat();
        &owned[..]
    };
    let mut telemetry = 0u64;
    let mut excluded = Vec::new();
    let stats = read_recording_bytes(bytes, |item| match item {
        RecordItem::Telemetry(_) => telemetry += 1,
        RecordItem::ChunkExcluded(c) => excluded.push(c),
        _ => {}
    })
    .expect("an input with the magic always gets statistics");
    assert_eq!(stats.file_bytes, bytes.len() as u64);
    assert_eq!(stats.telemetry_samples, telemetry);
    assert_eq!(stats.excluded_chunks, excluded);
    assert!(stats.messages >= stats.telemetry_samples + stats.other_messages);
    if let Some(t) = &stats.truncation {
        assert!(t.last_good_offset <= bytes.len() as u64);
        assert_eq!(t.last_good_offset + t.skipped_bytes, bytes.len() as u64);
    }
    let mut last = 0;
    for c in &stats.excluded_chunks {
        assert!(c.offset >= last && c.offset < bytes.len() as u64, "{c:?}");
        last = c.offset;
        if let (Some(t), Some(m)) = (c.telemetry_samples, c.messages) {
            assert!(t <= m, "{c:?}");
        }
    }
});
