//! Encode and decode throughput of telemetry frames, against bare postcard.
//!
//! Each group runs the framed codec (postcard + CRC-32 + COBS + delimiter, through
//! [`Decoder`]) side by side with plain `postcard::to_slice` / `from_bytes` of the
//! same `(seq, message)`, so the cost of framing reads as a ratio. Throughput is in
//! frames (elements) per second.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use heapless::Vec;
use hopbench_protocol::{
    encode_frame, Decoder, DeviceMessage, FeedResult, Phase, Sample, TelemetryBatch, MAX_FRAME_LEN,
    TELEMETRY_BATCH_MAX,
};

fn telemetry(n: usize) -> DeviceMessage {
    let mut samples = Vec::new();
    for i in 0..n {
        let t = i as f32 * 5e-4;
        samples
            .push(Sample {
                index: 1_000_000 + i as u32,
                time_us: 500_000_000 + 500 * i as u64,
                speed_rad_s: 150.0 + t,
                current_a: 0.8 - t,
                voltage_v: 6.1 + t,
                reference_rad_s: 150.5,
                phase: Phase::Hold,
            })
            .unwrap();
    }
    DeviceMessage::Telemetry(TelemetryBatch { samples })
}

fn codec(c: &mut Criterion) {
    for (label, n) in [("1 sample", 1), ("full batch", TELEMETRY_BATCH_MAX)] {
        let message = telemetry(n);
        let seq = 123_456u32;

        let mut group = c.benchmark_group(format!("encode/{label}"));
        group.throughput(Throughput::Elements(1));
        group.bench_function(BenchmarkId::new("postcard", n), |b| {
            let mut out = [0u8; MAX_FRAME_LEN];
            b.iter(|| {
                postcard::to_slice(black_box(&(seq, &message)), &mut out)
                    .unwrap()
                    .len()
            })
        });
        group.bench_function(BenchmarkId::new("frame", n), |b| {
            let mut out = [0u8; MAX_FRAME_LEN];
            b.iter(|| encode_frame(black_box(seq), black_box(&message), &mut out).unwrap())
        });
        group.finish();

        let bare = postcard::to_allocvec(&(seq, &message)).unwrap();
        let mut wire = [0u8; MAX_FRAME_LEN];
        let len = encode_frame(seq, &message, &mut wire).unwrap();
        let wire = &wire[..len];

        let mut group = c.benchmark_group(format!("decode/{label}"));
        group.throughput(Throughput::Elements(1));
        group.bench_function(BenchmarkId::new("postcard", n), |b| {
            b.iter(|| postcard::from_bytes::<(u32, DeviceMessage)>(black_box(&bare)).unwrap())
        });
        group.bench_function(BenchmarkId::new("frame", n), |b| {
            let mut decoder = Decoder::new();
            b.iter(|| match decoder.feed::<DeviceMessage>(black_box(wire)) {
                FeedResult::Frame { frame, .. } => frame,
                other => panic!("{other:?}"),
            })
        });
        group.finish();
    }
}

criterion_group!(benches, codec);
criterion_main!(benches);
