//! The daemon's tap on the device stream: every byte the session reads is also
//! decoded here into the live feed and the link health, and an EmergencyStop can be
//! slipped in between two of the session's frames at any time.
//!
//! The session keeps sole use of the stream for its requests and replies; the tap only
//! watches the bytes go by. Decoding a copy of the stream costs far less than the
//! session's own work (the codec runs at millions of frames per second), and
//! publishing never waits, so the tap cannot slow an experiment down.
//!
//! Every message is published with the log time its recording gives it
//! ([`crate::live::Stamped`]): device time on the session's epoch, which the session
//! hands the tap once its handshake is done ([`Tap::set_epoch`]). Until then (the
//! handshake's own Status) the tap estimates the epoch as the session does, from
//! the first device time it sees and the wall clock.
//!
//! [`TapWatch`] puts a tap of its own on every link a campaign or traverse opens,
//! the daemon's board or each experiment's fresh mock alike.

use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::task::{Context, Poll, Waker};
use std::time::{SystemTime, UNIX_EPOCH};

use hopbench_protocol::{
    frame::encode_frame_vec, Decoder, DeviceMessage, EventKind, HostMessage, LinkCounters, Phase,
};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};

use super::api::LiveMessage;
use super::live::LiveFeed;
use super::state::{EmergencyLine, Shared};
use hopbench_bench::campaign::flight::{LinkWatch, WatchedLink};
use hopbench_bench::link::transport::BoxStream;
use hopbench_recording::{EventRecord, LinkRecord, TelemetryRecord};

/// Sequence number of the EmergencyStop frames the tap injects (far from the
/// session's own numbers, so the device's answer is recognisably not the session's).
pub const EMERGENCY_SEQ: u32 = 0xE5E5_0000;

/// Watches decoded device frames: link counters, sample loss, live messages.
#[derive(Debug, Default)]
struct Watch {
    decoder: Decoder,
    counters: LinkCounters,
    last_index: Option<u32>,
    decimation: Option<u32>,
    last_time_us: u64,
    /// The session's epoch (host wall-clock ns at device time 0), once known.
    epoch_ns: Option<u64>,
}

fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

impl Watch {
    /// The log time of device time `time_us`, as the recording computes it.
    fn log_time(&mut self, time_us: u64) -> u64 {
        // Before the session's epoch is known: estimated as the session does.
        let epoch = *self
            .epoch_ns
            .get_or_insert_with(|| wall_ns().saturating_sub(time_us.saturating_mul(1000)));
        epoch.saturating_add(time_us.saturating_mul(1000))
    }
}

#[derive(Default)]
struct Inject {
    pending: Vec<u8>,
    /// The session's last write ended a frame (or nothing was written yet).
    at_boundary: bool,
    read_waker: Option<Waker>,
}

/// The shared side of a tap: owned by the tapped stream and the emergency line.
pub struct Tap {
    shared: Arc<Shared>,
    live: LiveFeed,
    watch: Mutex<Watch>,
    inject: Mutex<Inject>,
    alive: AtomicBool,
}

impl Tap {
    /// A tap reporting into `shared`.
    pub fn new(shared: Arc<Shared>) -> Arc<Self> {
        Arc::new(Self {
            live: shared.live.clone(),
            shared,
            watch: Mutex::new(Watch::default()),
            inject: Mutex::new(Inject {
                at_boundary: true,
                ..Inject::default()
            }),
            alive: AtomicBool::new(true),
        })
    }

    /// Wraps the device stream; the session gets the wrapper.
    pub fn wrap(self: &Arc<Self>, inner: BoxStream) -> TappedStream {
        TappedStream {
            inner,
            tap: self.clone(),
        }
    }

    /// Marks the stream gone (unplug): an EmergencyStop has nowhere to go.
    pub fn close(&self) {
        self.alive.store(false, Ordering::SeqCst);
    }

    /// Sets the session's epoch (host wall-clock ns at device time 0, from its
    /// handshake): from now on messages are stamped with the recording's log times.
    pub fn set_epoch(&self, epoch_ns: u64) {
        let mut w = self.watch.lock().unwrap_or_else(|p| p.into_inner());
        w.epoch_ns = Some(epoch_ns);
    }

    /// Counts the frames and samples in `bytes` and, when anyone watches the live
    /// feed, publishes them; with no subscriber (an idle daemon nobody watches)
    /// nothing is built or allocated per sample.
    fn observe(&self, bytes: &[u8]) {
        let publish = self.live.has_subscribers();
        let mut w = self.watch.lock().unwrap_or_else(|p| p.into_inner());
        let w = &mut *w;
        let mut samples = 0u64;
        let mut lost = 0u64;
        let mut device: Option<LinkRecord> = None;
        let mut out: Vec<(u64, LiveMessage)> = Vec::new();
        let mut decoder = std::mem::take(&mut w.decoder);
        decoder.feed_all::<DeviceMessage>(bytes, |frame| match frame {
            Err(e) => w.counters.count_error(e),
            Ok(f) => {
                w.counters.frames_received = w.counters.frames_received.wrapping_add(1);
                match f.message {
                    DeviceMessage::Telemetry(batch) => {
                        for s in &batch.samples {
                            samples += 1;
                            if let Some(prev) = w.last_index {
                                let delta = s.index.wrapping_sub(prev);
                                if delta > 0 && delta < 1 << 24 {
                                    let dec = w.decimation.map_or(delta, |d| d.min(delta));
                                    w.decimation = Some(dec);
                                    lost += u64::from(delta / dec).saturating_sub(1);
                                }
                            }
                            w.last_index = Some(s.index);
                            w.last_time_us = s.time_us;
                            if publish {
                                out.push((
                                    s.time_us,
                                    LiveMessage::Telemetry(TelemetryRecord::from(s)),
                                ));
                            }
                        }
                    }
                    DeviceMessage::Event(e) => {
                        if let EventKind::PhaseChange {
                            to: Phase::Idle | Phase::Fault,
                            ..
                        } = e.kind
                        {
                            // Telemetry pauses between experiments: not a loss.
                            w.last_index = None;
                        }
                        if publish {
                            out.push((e.time_us, LiveMessage::Event(EventRecord::from(&e))));
                        }
                    }
                    DeviceMessage::Status(s) => {
                        let record = LinkRecord::from_counters(s.time_us, &s.link);
                        device = Some(record);
                        if publish {
                            out.push((s.time_us, LiveMessage::Link(record)));
                        }
                    }
                    _ => {}
                }
            }
        });
        w.decoder = decoder;
        let host = LinkRecord::from_counters(w.last_time_us, &w.counters);
        self.shared.with_link(|l| {
            l.host = host;
            if device.is_some() {
                l.device = device;
            }
            l.samples += samples;
            l.samples_lost += lost;
        });
        for (t, m) in out {
            self.live.publish_at(Some(w.log_time(t)), m);
        }
    }
}

impl EmergencyLine for Tap {
    fn emergency_stop(&self) -> bool {
        if !self.alive.load(Ordering::SeqCst) {
            return false;
        }
        let frame = match encode_frame_vec(EMERGENCY_SEQ, &HostMessage::EmergencyStop) {
            Ok(f) => f,
            Err(_) => return false,
        };
        let mut inj = self.inject.lock().unwrap_or_else(|p| p.into_inner());
        inj.pending.extend_from_slice(&frame);
        // The session is always waiting to read: waking its read gets the frame out.
        if let Some(w) = inj.read_waker.take() {
            w.wake();
        }
        true
    }
}

/// The daemon's [`LinkWatch`]: each link a campaign or traverse opens gets a [`Tap`]
/// of its own, told its session's epoch after the handshake, and an emergency stop
/// goes to every link still open (concurrent mock experiments included).
pub struct TapWatch {
    shared: Arc<Shared>,
    taps: Mutex<Vec<Weak<Tap>>>,
}

impl TapWatch {
    /// A watch reporting into `shared`; the caller makes it the emergency line.
    pub fn new(shared: Arc<Shared>) -> Arc<Self> {
        Arc::new(Self {
            shared,
            taps: Mutex::new(Vec::new()),
        })
    }
}

impl LinkWatch for TapWatch {
    fn watch(&self, stream: BoxStream) -> WatchedLink {
        let tap = Tap::new(self.shared.clone());
        let tapped = tap.wrap(stream);
        let mut taps = self.taps.lock().unwrap_or_else(|p| p.into_inner());
        // A link whose session is gone has dropped its tap.
        taps.retain(|t| t.strong_count() > 0);
        taps.push(Arc::downgrade(&tap));
        WatchedLink {
            stream: Box::new(tapped),
            on_connected: Box::new(move |epoch_ns| tap.set_epoch(epoch_ns)),
        }
    }
}

impl EmergencyLine for TapWatch {
    fn emergency_stop(&self) -> bool {
        let taps: Vec<Arc<Tap>> = self
            .taps
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .filter_map(Weak::upgrade)
            .collect();
        // Every open link gets the stop, whichever answered first.
        taps.iter()
            .map(|t| t.emergency_stop())
            .fold(false, |reached, r| reached | r)
    }
}

/// The device stream as the session sees it, observed by a [`Tap`].
pub struct TappedStream {
    inner: BoxStream,
    tap: Arc<Tap>,
}

impl TappedStream {
    /// Writes out injected bytes if the session is between frames.
    fn poll_inject(&mut self, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        let tap = self.tap.clone();
        let mut inj = tap.inject.lock().unwrap_or_else(|p| p.into_inner());
        while !inj.pending.is_empty() && inj.at_boundary {
            match Pin::new(&mut self.inner).poll_write(cx, &inj.pending) {
                Poll::Ready(Ok(0)) => {
                    return Poll::Ready(Err(std::io::ErrorKind::WriteZero.into()))
                }
                Poll::Ready(Ok(n)) => {
                    inj.pending.drain(..n);
                    if inj.pending.is_empty() {
                        drop(inj);
                        return Pin::new(&mut self.inner).poll_flush(cx);
                    }
                }
                Poll::Ready(Err(e)) => return Poll::Ready(Err(e)),
                Poll::Pending => return Poll::Pending,
            }
        }
        Poll::Ready(Ok(()))
    }
}

impl AsyncRead for TappedStream {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        {
            let mut inj = self.tap.inject.lock().unwrap_or_else(|p| p.into_inner());
            inj.read_waker = Some(cx.waker().clone());
        }
        // An injection that cannot go out now is retried at the next poll.
        if let Poll::Ready(Err(e)) = self.poll_inject(cx) {
            return Poll::Ready(Err(e));
        }
        let before = buf.filled().len();
        let r = Pin::new(&mut self.inner).poll_read(cx, buf);
        if let Poll::Ready(Ok(())) = &r {
            let new = &buf.filled()[before..];
            if new.is_empty() {
                self.tap.close();
            } else {
                self.tap.observe(new);
            }
        }
        if let Poll::Ready(Err(_)) = &r {
            self.tap.close();
        }
        r
    }
}

impl AsyncWrite for TappedStream {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        match self.poll_inject(cx) {
            Poll::Ready(Ok(())) => {}
            Poll::Ready(Err(e)) => return Poll::Ready(Err(e)),
            Poll::Pending => return Poll::Pending,
        }
        let r = Pin::new(&mut self.inner).poll_write(cx, buf);
        if let Poll::Ready(Ok(n)) = &r {
            if *n > 0 {
                let mut inj = self.tap.inject.lock().unwrap_or_else(|p| p.into_inner());
                inj.at_boundary = buf[*n - 1] == 0;
            }
        }
        r
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        match self.poll_inject(cx) {
            Poll::Ready(Ok(())) => {}
            other => return other,
        }
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::queue::Queue;
    use hopbench_protocol::{Sample, TelemetryBatch};
    use hopbench_recording::Phase;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    fn shared(dir: &std::path::Path) -> Arc<Shared> {
        Arc::new(Shared::new(
            dir.to_path_buf(),
            Queue::open(dir).unwrap(),
            "test".into(),
            LiveFeed::new(64),
        ))
    }

    fn telemetry(seq: u32, indices: &[u32]) -> Vec<u8> {
        let mut batch = TelemetryBatch::default();
        for &i in indices {
            batch
                .samples
                .push(Sample {
                    index: i,
                    time_us: u64::from(i) * 500,
                    ..Sample::default()
                })
                .unwrap();
        }
        encode_frame_vec(seq, &DeviceMessage::Telemetry(batch)).unwrap()
    }

    #[tokio::test]
    async fn bytes_pass_unchanged_while_samples_and_gaps_are_counted_and_published() {
        let dir = tempfile::tempdir().unwrap();
        let shared = shared(dir.path());
        let mut sub = shared.live.subscribe();
        let tap = Tap::new(shared.clone());
        let (device, host) = tokio::io::duplex(4096);
        let mut stream = tap.wrap(Box::new(host));
        let mut device = device;
        let mut bytes = telemetry(1, &[10, 12, 14]);
        bytes.extend(telemetry(2, &[20, 22])); // 16 and 18 are missing
        bytes.extend([1, 2, 3, 0]); // garbage
        device.write_all(&bytes).await.unwrap();
        let mut got = vec![0u8; bytes.len()];
        stream.read_exact(&mut got).await.unwrap();
        assert_eq!(got, bytes);
        let link = shared.with_link(|l| *l);
        assert_eq!(link.samples, 5);
        assert_eq!(link.samples_lost, 2);
        assert_eq!(link.host.frames_received, 2);
        assert_eq!(
            link.host.bad_cobs
                + link.host.bad_crc
                + link.host.undecodable
                + link.host.oversize
                + link.host.wrong_version,
            1
        );
        match sub.next().await.unwrap() {
            LiveMessage::Telemetry(t) => assert_eq!(t.index, 10),
            other => panic!("{other:?}"),
        }
    }

    #[tokio::test]
    async fn an_emergency_stop_goes_out_between_frames_even_while_the_session_only_reads() {
        let dir = tempfile::tempdir().unwrap();
        let tap = Tap::new(shared(dir.path()));
        let (mut device, host) = tokio::io::duplex(4096);
        let mut stream = tap.wrap(Box::new(host));
        // The session is blocked reading when the stop is requested.
        let reader = tokio::spawn(async move {
            let mut b = [0u8; 1];
            stream.read_exact(&mut b).await.unwrap();
            stream
        });
        tokio::task::yield_now().await;
        assert!(tap.emergency_stop());
        let expected = encode_frame_vec(EMERGENCY_SEQ, &HostMessage::EmergencyStop).unwrap();
        let mut got = vec![0u8; expected.len()];
        device.read_exact(&mut got).await.unwrap();
        assert_eq!(got, expected);
        device.write_all(&[0]).await.unwrap();
        let mut stream = reader.await.unwrap();

        // Mid-frame (a partial write without its delimiter) the stop waits for the end.
        stream.write_all(&[5, 6]).await.unwrap();
        assert!(tap.emergency_stop());
        stream.write_all(&[7, 0]).await.unwrap();
        stream.flush().await.unwrap();
        let mut got = vec![0u8; 4 + expected.len()];
        device.read_exact(&mut got).await.unwrap();
        assert_eq!(&got[..4], &[5, 6, 7, 0]);
        assert_eq!(&got[4..], &expected[..]);
    }

    #[tokio::test]
    async fn live_messages_carry_the_log_times_of_the_recording() {
        use hopbench_bench::campaign::file::DEFAULT_CONTROLLER;
        use hopbench_bench::campaign::flight::{Flyer, Target};
        use hopbench_bench::experiment::{BrakeMode, ExperimentSpec};
        use hopbench_model::params::Params;
        use hopbench_recording::TOPIC_TELEMETRY;
        use std::collections::BTreeMap;
        use tokio_util::sync::CancellationToken;

        let dir = tempfile::tempdir().unwrap();
        let shared = Arc::new(Shared::new(
            dir.path().to_path_buf(),
            Queue::open(dir.path()).unwrap(),
            "mock".into(),
            LiveFeed::new(1 << 16),
        ));
        let mut sub = shared.live.subscribe();
        // A 1.5 s brake on the flat-out mock, watched as the daemon watches campaigns.
        let target = Target::mock().watched(TapWatch::new(shared.clone()));
        drop(shared);
        let mut flyer = Flyer::new(target, Params::default_paper(), &DEFAULT_CONTROLLER).unwrap();
        let spec = ExperimentSpec::new("t", 300.0, BrakeMode::Ramp { time_s: 1.5 });
        let path = dir.path().join("t.mcap");
        let outcome = flyer
            .fly(&spec, 7, &path, &CancellationToken::new())
            .await
            .unwrap();
        assert_eq!(outcome.outcome, hopbench_recording::Outcome::Completed);
        // The feed ends with its last publisher.
        drop(flyer);
        let mut live: BTreeMap<u32, (u64, Phase)> = BTreeMap::new();
        while let Some(m) = sub.next_stamped().await {
            match m.message {
                LiveMessage::Telemetry(t) => {
                    live.insert(t.index, (m.log_time_ns.expect("stamped"), t.phase));
                }
                LiveMessage::Lagged { missed } => panic!("lost {missed} messages"),
                _ => assert!(m.log_time_ns.is_some(), "{m:?}"),
            }
        }
        let bytes = std::fs::read(&path).unwrap();
        let mut recorded: BTreeMap<u32, u64> = BTreeMap::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            if m.channel.topic == TOPIC_TELEMETRY {
                let t: TelemetryRecord = serde_json::from_slice(&m.data).unwrap();
                recorded.insert(t.index, m.log_time);
            }
        }
        assert!(recorded.len() > 1000, "{} samples", recorded.len());
        for (index, log_time) in &recorded {
            assert_eq!(
                live.get(index).map(|l| l.0),
                Some(*log_time),
                "sample {index}"
            );
        }
        // On the viewer's axis the brake spans its device time.
        let brake: Vec<u64> = live
            .values()
            .filter(|l| l.1 == Phase::Brake)
            .map(|l| l.0)
            .collect();
        let span_s = (brake.last().unwrap() - brake.first().unwrap()) as f64 * 1e-9;
        assert!((span_s - 1.5).abs() < 0.01, "the brake spans {span_s} s");
    }

    #[tokio::test]
    async fn a_closed_stream_reports_that_the_stop_reached_nobody() {
        let dir = tempfile::tempdir().unwrap();
        let tap = Tap::new(shared(dir.path()));
        let (device, host) = tokio::io::duplex(64);
        let mut stream = tap.wrap(Box::new(host));
        drop(device);
        let mut b = [0u8; 4];
        assert_eq!(stream.read(&mut b).await.unwrap(), 0);
        assert!(!tap.emergency_stop());
    }
}
