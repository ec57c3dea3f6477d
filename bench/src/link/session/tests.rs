//! The session against a scripted device on an in-memory stream.
//!
//! The device task decodes the host's frames with the protocol's [`Decoder`], logs
//! them and answers each as its test's script says (replies, raw bytes, waits, a
//! hang-up). Tests run on tokio's paused clock: every reply timeout, heartbeat and
//! link-silence limit elapses in virtual time, instantly and always in the same
//! order, so the durations asserted below are exact properties of the session's
//! logic, not measurements.
use std::future::Future;
use std::sync::{Arc, Mutex};

use hopbench_protocol::{
    encode_frame, Decoder, HelloAck, LinkCounters, Sample, TelemetryBatch, MAX_FRAME_LEN,
};
use tokio::io::DuplexStream;

use super::*;

/// What the scripted device does in answer to one host frame (a few per frame:
/// their size does not matter).
#[allow(clippy::large_enum_variant)]
enum Out {
    /// Sends this message in a valid frame.
    Msg(DeviceMessage),
    /// Sends these bytes as they are.
    Raw(Vec<u8>),
    /// Waits this long (virtual time), reading nothing meanwhile.
    Wait(Duration),
    /// Closes the link.
    Hangup,
}

/// The scripted device's state, visible to its script.
struct Dev {
    /// Sequence number of the device's last frame.
    seq: u32,
    /// Device clock, µs.
    time_us: u64,
    /// Phase reported in Status replies.
    phase: Phase,
}

impl Dev {
    fn status(&self, seq: u32) -> DeviceMessage {
        DeviceMessage::Status(Status {
            seq,
            phase: self.phase,
            latched_faults: 0,
            configured: false,
            time_us: self.time_us,
            link: LinkCounters::default(),
        })
    }

    /// One telemetry sample at the device's clock (a 2 kHz tick index).
    fn telemetry(&self) -> DeviceMessage {
        let mut batch = TelemetryBatch::default();
        batch
            .samples
            .push(Sample {
                index: (self.time_us / 500) as u32,
                time_us: self.time_us,
                phase: self.phase,
                ..Sample::default()
            })
            .unwrap();
        DeviceMessage::Telemetry(batch)
    }
}

fn hello_ack(seq: u32) -> HelloAck {
    HelloAck {
        seq,
        protocol_version: PROTOCOL_VERSION as u16,
        schema_fingerprint: SCHEMA_FINGERPRINT,
        firmware_version: "0.1.0-test".try_into().unwrap(),
        build_id: "scripted".try_into().unwrap(),
        device_id: [7; 16],
        sample_time_us: 500,
        limits: Limits {
            supply_voltage_v: 24.0,
            supply_current_a: 2.0,
            max_speed_rad_s: 500.0,
            max_current_a: 5.0,
        },
    }
}

/// A well-behaved device's answer: HelloAck, Status, Pong, and Ack for the rest.
fn answer(dev: &mut Dev, seq: u32, msg: &HostMessage) -> Vec<Out> {
    vec![Out::Msg(match msg {
        HostMessage::Hello { .. } => DeviceMessage::HelloAck(hello_ack(seq)),
        HostMessage::GetStatus => dev.status(seq),
        HostMessage::Ping { nonce } => DeviceMessage::Pong { seq, nonce: *nonce },
        _ => DeviceMessage::Ack { seq },
    })]
}

/// Whether `msg` is part of the handshake (Hello, or the first GetStatus).
fn handshake_frame(msg: &HostMessage, statuses: &mut u32) -> bool {
    match msg {
        HostMessage::Hello { .. } => true,
        HostMessage::GetStatus if *statuses == 0 => {
            *statuses += 1;
            true
        }
        _ => false,
    }
}

/// A device frame whose version byte says `version`, as a peer of another protocol
/// version sends it. The raw frame starts with the (non-zero) version byte, so in
/// COBS it is the byte right after the leading code byte.
/// A protocol version other than this host's.
const OTHER_VERSION: u8 = PROTOCOL_VERSION + 1;

fn wrong_version_frame(seq: u32, msg: &DeviceMessage, version: u8) -> Vec<u8> {
    let mut buf = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(seq, msg, &mut buf).unwrap();
    assert_eq!(buf[1], PROTOCOL_VERSION);
    buf[1] = version;
    buf[..n].to_vec()
}

/// Every host frame the device received, in order.
#[derive(Clone, Default)]
struct Log(Arc<Mutex<Vec<(u32, HostMessage)>>>);

impl Log {
    fn frames(&self) -> Vec<(u32, HostMessage)> {
        self.0.lock().unwrap().clone()
    }

    /// Sequence numbers of the frames of request `name`.
    fn seqs(&self, name: &str) -> Vec<u32> {
        self.frames()
            .into_iter()
            .filter(|(_, m)| m.name() == name)
            .map(|(s, _)| s)
            .collect()
    }

    fn count(&self, name: &str) -> usize {
        self.seqs(name).len()
    }
}

type Script = Box<dyn FnMut(&mut Dev, u32, &HostMessage) -> Vec<Out> + Send>;

/// Starts a device in `phase` that answers per `script`; returns the host's end of
/// the link and the log of what the device received.
fn device(phase: Phase, script: Script) -> (DuplexStream, Log) {
    let (host, mut link) = tokio::io::duplex(1 << 20);
    let log = Log::default();
    let seen = log.clone();
    let mut script = script;
    tokio::spawn(async move {
        let mut dev = Dev {
            seq: 0,
            time_us: 1_000_000,
            phase,
        };
        let mut decoder = Decoder::new();
        let mut buf = vec![0u8; 4096];
        loop {
            let n = match link.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(n) => n,
            };
            let mut frames = Vec::new();
            decoder.feed_all::<HostMessage>(&buf[..n], |r| {
                frames.push(r.expect("the host sends only valid frames"))
            });
            for f in frames {
                seen.0.lock().unwrap().push((f.seq, f.message.clone()));
                for out in script(&mut dev, f.seq, &f.message) {
                    let bytes = match out {
                        Out::Msg(m) => {
                            dev.seq += 1;
                            let mut b = [0u8; MAX_FRAME_LEN];
                            let k = encode_frame(dev.seq, &m, &mut b).unwrap();
                            b[..k].to_vec()
                        }
                        Out::Raw(b) => b,
                        Out::Wait(d) => {
                            tokio::time::sleep(d).await;
                            continue;
                        }
                        Out::Hangup => return,
                    };
                    if link.write_all(&bytes).await.is_err() {
                        return;
                    }
                }
            }
        }
    });
    (host, log)
}

/// `fut`, failing the test instead of hanging if it takes ten minutes of virtual
/// time (a session that never gives up).
async fn bounded<F: Future>(fut: F) -> F::Output {
    tokio::time::timeout(Duration::from_secs(600), fut)
        .await
        .expect("the session never returned")
}

async fn connect(stream: DuplexStream) -> Session {
    bounded(Session::connect(stream, SessionOptions::default()))
        .await
        .expect("handshake")
}

#[tokio::test(start_paused = true)]
async fn a_good_handshake_reads_the_identity_and_aligns_the_clock() {
    let (stream, log) = device(Phase::Idle, Box::new(answer));
    let s = connect(stream).await;
    assert_eq!(s.info().firmware_version, "0.1.0-test");
    assert_eq!(s.info().build_id, "scripted");
    assert_eq!(s.info().device_id_hex(), "07".repeat(16));
    assert_eq!(s.info().sample_time_us, 500);
    assert_eq!(s.device_time_us(), 1_000_000);
    assert!(s.epoch_ns() > 0);
    let names: Vec<&str> = log.frames().iter().map(|(_, m)| m.name()).collect();
    assert_eq!(names, ["hello", "get_status"]);
    assert_eq!(log.seqs("hello"), [1]);
    assert_eq!(log.seqs("get_status"), [2]);
}

#[tokio::test(start_paused = true)]
async fn a_request_without_reply_is_sent_attempts_times_then_fails() {
    // The device acknowledges heartbeats (the link is alive) but never answers Stop.
    let (stream, log) = device(
        Phase::Hold,
        Box::new(|dev, seq, msg| match msg {
            HostMessage::Stop => vec![],
            _ => answer(dev, seq, msg),
        }),
    );
    let mut s = connect(stream).await;
    let options = SessionOptions::default();
    let start = Instant::now();
    let e = bounded(s.command(HostMessage::Stop)).await.unwrap_err();
    assert_eq!(
        e,
        SessionError::NoReply {
            request: "stop",
            attempts: options.attempts,
            timeout: options.reply_timeout,
            seqs: log.seqs("stop"),
            detail: String::new(),
        }
    );
    let seqs = log.seqs("stop");
    assert_eq!(
        e.to_string(),
        format!(
            "no reply to stop: sent 3 time(s) (sequence numbers {}, {}, {}), waiting 1s each, \
             and its ack never came",
            seqs[0], seqs[1], seqs[2]
        )
    );
    let waited = start.elapsed();
    let expected = options.reply_timeout * options.attempts;
    assert!(
        waited >= expected && waited < expected + Duration::from_millis(10),
        "gave up after {waited:?}, expected {expected:?}"
    );
    let seqs = log.seqs("stop");
    assert_eq!(
        seqs.len(),
        options.attempts as usize,
        "one frame per attempt"
    );
    assert!(
        seqs.windows(2).all(|w| w[0] < w[1]),
        "each attempt has its own sequence number: {seqs:?}"
    );
    assert!(log.count("heartbeat") > 0, "heartbeats went on meanwhile");
    assert!(s.closed().is_none(), "no reply is not a lost link");
}

#[tokio::test(start_paused = true)]
async fn a_request_answered_at_its_last_attempt_succeeds() {
    let mut stops = 0;
    let (stream, log) = device(
        Phase::Hold,
        Box::new(move |dev, seq, msg| match msg {
            HostMessage::Stop => {
                // Only the third Stop frame is answered.
                stops += 1;
                if stops == 3 {
                    vec![Out::Msg(DeviceMessage::Ack { seq })]
                } else {
                    vec![]
                }
            }
            _ => answer(dev, seq, msg),
        }),
    );
    let mut s = connect(stream).await;
    bounded(s.command(HostMessage::Stop)).await.unwrap();
    assert_eq!(log.count("stop"), 3);
    // Commands that must not be repeated blindly are sent once.
    let e = bounded(s.command_attempts(HostMessage::Stop, 1))
        .await
        .unwrap_err();
    assert!(
        matches!(e, SessionError::NoReply { attempts: 1, .. }),
        "{e:?}"
    );
    assert_eq!(log.count("stop"), 4);
}

#[tokio::test(start_paused = true)]
async fn a_silent_link_is_lost_after_the_silence_timeout() {
    // After the handshake the device reads everything and says nothing.
    let mut frames = 0;
    let (stream, _log) = device(
        Phase::Idle,
        Box::new(move |dev, seq, msg| {
            if handshake_frame(msg, &mut frames) {
                answer(dev, seq, msg)
            } else {
                vec![]
            }
        }),
    );
    let mut s = connect(stream).await;
    let options = SessionOptions::default();
    let start = Instant::now();
    let e = bounded(s.next_message()).await.unwrap_err();
    assert_eq!(e, SessionError::LinkSilent(options.link_silence));
    let waited = start.elapsed();
    assert!(
        waited >= options.link_silence && waited < options.link_silence + Duration::from_millis(10),
        "declared silent after {waited:?}"
    );
    assert!(
        matches!(s.closed(), Some(Disconnect::Silent(_))),
        "{:?}",
        s.closed()
    );
    // The session stays closed: nothing is sent on a lost link.
    let e = bounded(s.status()).await.unwrap_err();
    assert!(matches!(e, SessionError::Disconnected(_)), "{e:?}");
}

#[tokio::test(start_paused = true)]
async fn a_link_that_falls_silent_during_a_request_is_lost_not_unanswered() {
    let mut frames = 0;
    let (stream, log) = device(
        Phase::Idle,
        Box::new(move |dev, seq, msg| {
            if handshake_frame(msg, &mut frames) {
                answer(dev, seq, msg)
            } else {
                vec![]
            }
        }),
    );
    let options = SessionOptions {
        attempts: 10,
        ..SessionOptions::default()
    };
    let mut s = bounded(Session::connect(stream, options.clone()))
        .await
        .unwrap();
    let e = bounded(s.status()).await.unwrap_err();
    assert_eq!(e, SessionError::LinkSilent(options.link_silence));
    // 5 s of silence at 1 s per attempt: the fifth attempt was the last one sent.
    assert_eq!(log.count("get_status"), 1 + 5);
}

#[tokio::test(start_paused = true)]
async fn a_device_that_hangs_up_ends_the_session() {
    let mut frames = 0;
    let (stream, _log) = device(
        Phase::Idle,
        Box::new(move |dev, seq, msg| {
            if handshake_frame(msg, &mut frames) {
                answer(dev, seq, msg)
            } else {
                vec![Out::Hangup]
            }
        }),
    );
    let mut s = connect(stream).await;
    let e = bounded(s.command(HostMessage::Stop)).await.unwrap_err();
    assert!(
        matches!(&e, SessionError::Disconnected(Disconnect::EndOfStream)),
        "{e:?}"
    );
    assert!(s.closed().is_some());
}

#[tokio::test(start_paused = true)]
async fn a_late_reply_to_a_retried_request_is_counted_stray_and_ignored() {
    // The first Stop is answered after 1.5 s, when the host has sent it again; the
    // late Nack must neither fail nor end the second attempt.
    let mut stops = 0;
    let (stream, log) = device(
        Phase::Hold,
        Box::new(move |dev, seq, msg| match msg {
            HostMessage::Stop => {
                stops += 1;
                if stops == 1 {
                    vec![
                        Out::Wait(Duration::from_millis(1500)),
                        Out::Msg(DeviceMessage::Nack {
                            seq,
                            reason: NackReason::InvalidInState,
                        }),
                    ]
                } else {
                    vec![Out::Msg(DeviceMessage::Ack { seq })]
                }
            }
            _ => answer(dev, seq, msg),
        }),
    );
    let mut s = connect(stream).await;
    assert_eq!(s.stray_replies(), 0);
    bounded(s.command(HostMessage::Stop)).await.unwrap();
    assert_eq!(log.count("stop"), 2);
    assert_eq!(s.stray_replies(), 1);
}

#[tokio::test(start_paused = true)]
async fn a_duplicate_reply_is_stray_for_the_next_request_and_skipped_by_next_message() {
    let mut frames = 0;
    let (stream, _log) = device(
        Phase::Idle,
        Box::new(move |dev, seq, msg| {
            if handshake_frame(msg, &mut frames) {
                return answer(dev, seq, msg);
            }
            match msg {
                // Every Status twice.
                HostMessage::GetStatus => {
                    vec![Out::Msg(dev.status(seq)), Out::Msg(dev.status(seq))]
                }
                HostMessage::Ping { nonce } => {
                    dev.time_us += 500;
                    vec![
                        Out::Msg(DeviceMessage::Pong { seq, nonce: *nonce }),
                        Out::Msg(dev.telemetry()),
                    ]
                }
                _ => answer(dev, seq, msg),
            }
        }),
    );
    let mut s = connect(stream).await;
    let st = bounded(s.status()).await.unwrap();
    assert_eq!(st.phase, Phase::Idle);
    // The duplicate Status arrives while Stop waits for its Ack.
    bounded(s.command(HostMessage::Stop)).await.unwrap();
    assert_eq!(s.stray_replies(), 1);
    // A duplicate seen by next_message is not handed out: the telemetry is.
    bounded(s.status()).await.unwrap();
    let m = bounded(s.next_message()).await.unwrap();
    assert!(matches!(m, DeviceMessage::Telemetry(_)), "{m:?}");
    assert_eq!(s.device_time_us(), 1_000_500);
}

#[tokio::test(start_paused = true)]
async fn acks_of_other_requests_neither_end_a_request_nor_count_as_stray() {
    // Acks for other sequence numbers (heartbeat Acks, a stale one) come first.
    let (stream, _log) = device(
        Phase::Hold,
        Box::new(|dev, seq, msg| match msg {
            HostMessage::Stop => vec![
                Out::Msg(DeviceMessage::Ack {
                    seq: seq.wrapping_sub(1),
                }),
                Out::Msg(DeviceMessage::Ack { seq: seq + 1000 }),
                Out::Msg(dev.telemetry()),
                Out::Msg(DeviceMessage::Nack {
                    seq,
                    reason: NackReason::InvalidInState,
                }),
            ],
            _ => answer(dev, seq, msg),
        }),
    );
    let mut s = connect(stream).await;
    let e = bounded(s.command(HostMessage::Stop)).await.unwrap_err();
    assert_eq!(
        e,
        SessionError::Nack {
            request: "stop",
            reason: NackReason::InvalidInState
        },
        "the Nack carrying the Stop's number is its reply"
    );
    assert_eq!(s.stray_replies(), 0);
    // Telemetry received while waiting is kept for the caller.
    let m = s.take_pending().expect("the telemetry was kept");
    assert!(matches!(m, DeviceMessage::Telemetry(_)), "{m:?}");
    assert!(s.take_pending().is_none());
}

#[tokio::test(start_paused = true)]
async fn a_handshake_seeing_only_frames_of_another_version_is_a_version_mismatch() {
    let (stream, log) = device(
        Phase::Idle,
        Box::new(|_dev, seq, msg| {
            let reply = match msg {
                HostMessage::Hello { .. } => DeviceMessage::HelloAck(hello_ack(seq)),
                _ => DeviceMessage::Ack { seq },
            };
            vec![Out::Raw(wrong_version_frame(seq, &reply, OTHER_VERSION))]
        }),
    );
    let e = bounded(Session::connect(stream, SessionOptions::default()))
        .await
        .err()
        .expect("no session with a device of another version");
    assert_eq!(
        e,
        SessionError::VersionMismatch {
            device_version: Some(OTHER_VERSION as u16),
            device_fingerprint: None,
            host_version: PROTOCOL_VERSION as u16,
            host_fingerprint: SCHEMA_FINGERPRINT,
        }
    );
    assert!(
        e.to_string().contains(&format!("version {OTHER_VERSION}")),
        "{e}"
    );
    assert!(
        e.to_string().contains("its schema fingerprint is unknown"),
        "{e}"
    );
    assert!(!e.to_string().contains("0x00000000"), "{e}");
    assert_eq!(
        log.count("hello"),
        SessionOptions::default().attempts as usize
    );
}

#[tokio::test(start_paused = true)]
async fn a_handshake_seeing_nothing_is_no_reply_not_a_mismatch() {
    let (stream, log) = device(Phase::Idle, Box::new(|_, _, _| vec![]));
    let options = SessionOptions {
        link_silence: Duration::from_secs(60),
        ..SessionOptions::default()
    };
    let e = bounded(Session::connect(stream, options))
        .await
        .err()
        .expect("no session with a mute device");
    assert!(
        matches!(
            e,
            SessionError::NoReply {
                request: "hello",
                attempts: 3,
                ..
            }
        ),
        "{e:?}"
    );
    assert_eq!(log.count("hello"), 3);
}

#[tokio::test(start_paused = true)]
async fn a_nack_version_mismatch_to_hello_is_a_version_mismatch() {
    let (stream, log) = device(
        Phase::Idle,
        Box::new(|_dev, seq, _msg| {
            vec![Out::Msg(DeviceMessage::Nack {
                seq,
                reason: NackReason::VersionMismatch,
            })]
        }),
    );
    let e = bounded(Session::connect(stream, SessionOptions::default()))
        .await
        .err()
        .expect("refused");
    assert_eq!(
        e,
        SessionError::VersionMismatch {
            device_version: None,
            device_fingerprint: None,
            host_version: PROTOCOL_VERSION as u16,
            host_fingerprint: SCHEMA_FINGERPRINT,
        }
    );
    let text = e.to_string();
    assert!(
        text.contains(&format!(
            "the device refused protocol version {PROTOCOL_VERSION}"
        )),
        "{text}"
    );
    assert!(
        !text.contains("version 0") && !text.contains("0x00000000"),
        "{text}"
    );
    assert_eq!(log.count("hello"), 1, "a refusal is not retried");
}

#[tokio::test(start_paused = true)]
async fn a_hello_ack_of_another_schema_or_another_nack_fails_the_handshake() {
    let (stream, _log) = device(
        Phase::Idle,
        Box::new(|_dev, seq, _msg| {
            let mut h = hello_ack(seq);
            h.schema_fingerprint ^= 1;
            vec![Out::Msg(DeviceMessage::HelloAck(h))]
        }),
    );
    let e = bounded(Session::connect(stream, SessionOptions::default()))
        .await
        .err()
        .expect("refused");
    assert_eq!(
        e,
        SessionError::VersionMismatch {
            device_version: Some(PROTOCOL_VERSION as u16),
            device_fingerprint: Some(SCHEMA_FINGERPRINT ^ 1),
            host_version: PROTOCOL_VERSION as u16,
            host_fingerprint: SCHEMA_FINGERPRINT,
        }
    );

    let (stream, _log) = device(
        Phase::Idle,
        Box::new(|_dev, seq, _msg| {
            vec![Out::Msg(DeviceMessage::Nack {
                seq,
                reason: NackReason::Faulted,
            })]
        }),
    );
    let e = bounded(Session::connect(stream, SessionOptions::default()))
        .await
        .err()
        .expect("refused");
    assert_eq!(
        e,
        SessionError::Nack {
            request: "hello",
            reason: NackReason::Faulted
        }
    );
}

/// A device whose clock advances 5 ms per host frame, sending a sample after each
/// Ping and Heartbeat. `on` sees every frame first (after the clock advanced) and
/// may change the phase or answer it itself; Stop and ClearFault are acknowledged
/// otherwise. Also returns the device time and phase of every Status sent after the
/// handshake.
#[allow(clippy::type_complexity)]
fn clocked_device(
    phase: Phase,
    mut on: impl FnMut(&mut Dev, u32, &HostMessage) -> Option<Vec<Out>> + Send + 'static,
) -> (DuplexStream, Log, Arc<Mutex<Vec<(u64, Phase)>>>) {
    let statuses = Arc::new(Mutex::new(Vec::new()));
    let seen = statuses.clone();
    let mut frames = 0;
    let (stream, log) = device(
        phase,
        Box::new(move |dev, seq, msg| {
            let handshake = handshake_frame(msg, &mut frames);
            dev.time_us += 5_000;
            if let Some(outs) = on(dev, seq, msg) {
                return outs;
            }
            match msg {
                HostMessage::GetStatus => {
                    if !handshake {
                        seen.lock().unwrap().push((dev.time_us, dev.phase));
                    }
                    vec![Out::Msg(dev.status(seq))]
                }
                HostMessage::Ping { nonce } => vec![
                    Out::Msg(DeviceMessage::Pong { seq, nonce: *nonce }),
                    Out::Msg(dev.telemetry()),
                ],
                HostMessage::Heartbeat => vec![
                    Out::Msg(DeviceMessage::Ack { seq }),
                    Out::Msg(dev.telemetry()),
                ],
                _ => answer(dev, seq, msg),
            }
        }),
    );
    (stream, log, statuses)
}

#[tokio::test(start_paused = true)]
async fn the_idle_check_gives_up_after_its_device_time_limit() {
    // Stop is acknowledged, the device stays in Hold.
    let (stream, log, statuses) = clocked_device(Phase::Hold, |_, _, _| None);
    let mut s = connect(stream).await;
    let within = Duration::from_millis(200);
    let e = bounded(s.ensure_idle(within)).await.unwrap_err();
    match &e {
        SessionError::UnexpectedReply {
            request: "stop",
            got,
        } => {
            assert!(got.contains("still in phase hold after 200ms"), "{got}")
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(log.count("stop"), 1, "Stop is sent once");
    let statuses = statuses.lock().unwrap().clone();
    let limit = statuses[0].0 + within.as_micros() as u64;
    let (last, asked) = statuses.split_last().unwrap();
    assert!(last.0 > limit, "gave up at {} µs, limit {limit}", last.0);
    assert!(
        asked.iter().all(|&(t, _)| t <= limit),
        "went on past the limit: {statuses:?}"
    );
    assert!(asked.len() >= 3, "asked again while within: {statuses:?}");
}

#[tokio::test(start_paused = true)]
async fn the_idle_check_stops_a_running_profile_and_waits_for_idle() {
    // After the Stop the device is Stopping for 50 ms of device time, then Idle.
    let mut stopped_at = None;
    let (stream, log, statuses) = clocked_device(Phase::Hold, move |dev, _seq, msg| {
        match msg {
            HostMessage::Stop => {
                dev.phase = Phase::Stopping;
                stopped_at = Some(dev.time_us);
            }
            HostMessage::GetStatus if stopped_at.is_some_and(|t| dev.time_us >= t + 50_000) => {
                dev.phase = Phase::Idle;
            }
            _ => {}
        }
        None
    });
    let mut s = connect(stream).await;
    let st = bounded(s.ensure_idle(Duration::from_secs(1)))
        .await
        .unwrap();
    assert_eq!(st.phase, Phase::Idle);
    assert_eq!(log.count("stop"), 1, "a Stop in progress is not sent again");
    let phases: Vec<Phase> = statuses.lock().unwrap().iter().map(|s| s.1).collect();
    assert_eq!(phases.first(), Some(&Phase::Hold));
    assert_eq!(phases.last(), Some(&Phase::Idle));
    assert!(phases.contains(&Phase::Stopping), "{phases:?}");
}

#[tokio::test(start_paused = true)]
async fn the_idle_check_clears_a_latched_fault() {
    let (stream, log, _statuses) = clocked_device(Phase::Fault, |dev, _seq, msg| {
        if matches!(msg, HostMessage::ClearFault) {
            dev.phase = Phase::Idle;
        }
        None
    });
    let mut s = connect(stream).await;
    let st = bounded(s.ensure_idle(Duration::from_secs(1)))
        .await
        .unwrap();
    assert_eq!(st.phase, Phase::Idle);
    assert_eq!(log.count("clear_fault"), 1);
    assert_eq!(log.count("stop"), 0);
}

#[test]
fn sample_gaps_count_missing_indices() {
    let mut g = SampleGaps::new(1);
    assert_eq!(g.observe(10), 0, "the first sample has nothing before it");
    assert_eq!(g.observe(11), 0);
    assert_eq!(g.observe(14), 2);
    assert_eq!((g.received, g.lost), (3, 2));

    let mut g = SampleGaps::new(4);
    assert_eq!(g.observe(0), 0);
    assert_eq!(g.observe(4), 0);
    assert_eq!(g.observe(16), 2, "8 and 12 are missing");
    assert_eq!((g.received, g.lost), (3, 2));

    // Decimation 0 counts as 1.
    let mut g = SampleGaps::new(0);
    g.observe(1);
    assert_eq!(g.observe(3), 1);
}

#[test]
fn sample_gaps_follow_indices_across_the_wrap() {
    let mut g = SampleGaps::new(1);
    assert_eq!(g.observe(u32::MAX - 1), 0);
    assert_eq!(g.observe(u32::MAX), 0);
    assert_eq!(g.observe(0), 0, "0 follows u32::MAX");
    assert_eq!(g.observe(3), 2);
    assert_eq!((g.received, g.lost), (4, 2));

    let mut g = SampleGaps::new(1);
    g.observe(u32::MAX);
    assert_eq!(g.observe(2), 2, "0 and 1 are missing across the wrap");

    let mut g = SampleGaps::new(1);
    g.observe(u32::MAX - 2);
    assert_eq!(g.observe(1), 3, "u32::MAX - 1, u32::MAX and 0 are missing");

    let mut g = SampleGaps::new(8);
    g.observe(u32::MAX - 7);
    assert_eq!(
        g.observe(7),
        0,
        "u32::MAX - 7 + 8 wraps to 0; 7 is in the same gap"
    );
    assert_eq!(g.observe(23), 1, "after 7 comes 15, missing, then 23");
}

#[test]
fn repeated_or_older_samples_are_not_gaps() {
    let mut g = SampleGaps::new(1);
    g.observe(100);
    assert_eq!(g.observe(100), 0, "a repeat");
    assert_eq!(g.observe(50), 0, "an older sample");
    assert_eq!(g.lost, 0);
    assert_eq!(g.received, 3);
    // Counting resumes after the sample last seen.
    assert_eq!(g.observe(53), 2);

    let mut g = SampleGaps::new(1);
    g.observe(0);
    assert_eq!(g.observe(u32::MAX), 0, "one behind across the wrap");
}

/// A link opened while the device streams starts with the tail of a frame, which may
/// look like a frame of another version: that alone is not a version mismatch (a
/// mute device is still a missing HelloAck).
#[tokio::test(start_paused = true)]
async fn a_cut_first_piece_is_not_a_version_mismatch() {
    use tokio::io::AsyncWriteExt;
    // The tail of a frame: COBS-valid, its first raw byte not this version.
    let tail = [0x04u8, 0x09, 0x11, 0x22, 0x00];
    let (host, mut dev) = tokio::io::duplex(4096);
    dev.write_all(&tail).await.unwrap();
    let options = SessionOptions {
        link_silence: Duration::from_secs(60),
        ..SessionOptions::default()
    };
    let e = bounded(Session::connect(host, options))
        .await
        .err()
        .expect("nothing answers");
    assert!(
        matches!(
            e,
            SessionError::NoReply {
                request: "hello",
                ..
            }
        ),
        "{e:?}"
    );
    drop(dev);
}

/// A device streaming at 2 kHz as far as the host lets it see: every host frame is
/// answered (a Heartbeat with an Ack), and each is preceded by the next full batch of
/// telemetry, 4 ms of device time.
fn streaming(dev: &mut Dev, seq: u32, msg: &HostMessage) -> Vec<Out> {
    let mut batch = TelemetryBatch::default();
    for _ in 0..8 {
        dev.time_us += 500;
        batch
            .samples
            .push(Sample {
                index: (dev.time_us / 500) as u32,
                time_us: dev.time_us,
                phase: dev.phase,
                ..Sample::default()
            })
            .unwrap();
    }
    let mut out = vec![Out::Msg(DeviceMessage::Telemetry(batch))];
    out.extend(answer(dev, seq, msg));
    out
}

#[tokio::test(start_paused = true)]
async fn a_drain_reads_and_drops_everything_until_its_deadline_and_heartbeats_meanwhile() {
    let (stream, log) = device(Phase::Idle, Box::new(streaming));
    let mut s = connect(stream).await;
    // A request leaves the telemetry that came before its reply pending.
    bounded(s.status()).await.unwrap();
    let start = Instant::now();
    let until = start + Duration::from_secs(2);
    let pause = Duration::from_millis(20);
    let d = bounded(s.drain_until(until, pause, std::future::pending::<()>()))
        .await
        .unwrap();
    assert_eq!(Instant::now(), until, "ends at its deadline");
    assert!(!d.interrupted);
    // Every frame after the handshake's was read: the pending batch of the status
    // request, then one batch and one Ack per heartbeat, but for the answer to a
    // heartbeat sent at the deadline itself.
    let heartbeats = log.count("heartbeat") as u64;
    assert!(heartbeats >= 20, "one per 100 ms at least: {heartbeats}");
    let answered = d.samples / 8 - 1;
    assert!(
        answered == heartbeats || answered + 1 == heartbeats,
        "{d:?}, {heartbeats}"
    );
    assert_eq!(d.samples % 8, 0);
    assert_eq!(d.frames, 1 + 2 * answered);
    assert!(s.take_pending().is_none(), "nothing is kept");
    assert_eq!(s.counters().sequence_gaps, 0);
    // The device's sync points are not answered: no Ping went out.
    assert_eq!(log.count("ping"), 0);
}

#[tokio::test(start_paused = true)]
async fn a_drain_ends_at_its_interrupt_and_leaves_the_link_whole() {
    let (stream, log) = device(Phase::Idle, Box::new(streaming));
    let mut s = connect(stream).await;
    let start = Instant::now();
    let wake = tokio::time::sleep(Duration::from_millis(350));
    let d = bounded(s.drain_until(
        start + Duration::from_secs(3600),
        Duration::from_millis(20),
        wake,
    ))
    .await
    .unwrap();
    assert!(d.interrupted);
    assert_eq!(start.elapsed(), Duration::from_millis(350));
    assert!(d.samples > 0);
    // The session goes on: a request after it is answered.
    let status = bounded(s.status()).await.unwrap();
    assert_eq!(status.phase, Phase::Idle);
    assert_eq!(log.count("get_status"), 2);
    assert_eq!(s.counters().bad_crc + s.counters().bad_cobs, 0);
}

#[tokio::test(start_paused = true)]
async fn a_drain_reports_a_device_that_hangs_up() {
    let mut heartbeats = 0;
    let (stream, _log) = device(
        Phase::Idle,
        Box::new(move |dev, seq, msg| {
            if matches!(msg, HostMessage::Heartbeat) {
                heartbeats += 1;
                if heartbeats == 3 {
                    return vec![Out::Hangup];
                }
            }
            streaming(dev, seq, msg)
        }),
    );
    let mut s = connect(stream).await;
    let e = bounded(s.drain_until(
        Instant::now() + Duration::from_secs(60),
        Duration::from_millis(20),
        std::future::pending::<()>(),
    ))
    .await
    .unwrap_err();
    assert_eq!(e, SessionError::Disconnected(Disconnect::EndOfStream));
}

/// A device frame `msg` with one byte of it lost on the way: the host rejects it.
fn cut_frame(seq: u32, msg: &DeviceMessage) -> Vec<u8> {
    let mut buf = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(seq, msg, &mut buf).unwrap();
    let mut b = buf[..n].to_vec();
    b.remove(n / 2);
    b
}

#[tokio::test(start_paused = true)]
async fn a_lost_reply_is_asked_for_again_once_a_later_ping_is_answered() {
    // The first Status is cut on the way. The device answers in order, so the Pong of
    // the Ping the host sends after the frame it could not read shows the Status is
    // not coming: the host asks again at once, not after its reply timeout (it once
    // waited a whole second per lost reply, while a mock running flat out waited at
    // that reply's sync point for it, so the wall clock decided the rest of the run).
    let mut statuses = 0;
    let (stream, log) = device(
        Phase::Idle,
        Box::new(move |dev, seq, msg| match msg {
            HostMessage::GetStatus => {
                statuses += 1;
                if statuses == 1 {
                    dev.seq += 1;
                    vec![Out::Raw(cut_frame(dev.seq, &dev.status(seq)))]
                } else {
                    answer(dev, seq, msg)
                }
            }
            _ => answer(dev, seq, msg),
        }),
    );
    let start = Instant::now();
    let s = connect(stream).await;
    assert_eq!(start.elapsed(), Duration::ZERO, "asked again at once");
    let names: Vec<&str> = log.frames().iter().map(|(_, m)| m.name()).collect();
    assert_eq!(names, ["hello", "get_status", "ping", "get_status"]);
    let ping = log.frames()[2].1.clone();
    // The Ping has seen the HelloAck (device frame 1), not the lost Status.
    assert_eq!(ping, HostMessage::Ping { nonce: 1 });
    assert_eq!(s.counters().rejected(), 1);
    assert_eq!(s.device_time_us(), 1_000_000);

    // Lost every time: the request fails after its attempts without waiting for
    // any timeout, and says the replies were lost.
    let (stream, log) = device(
        Phase::Idle,
        Box::new(move |dev, seq, msg| match msg {
            HostMessage::Stop => {
                dev.seq += 1;
                vec![Out::Raw(cut_frame(dev.seq, &DeviceMessage::Ack { seq }))]
            }
            _ => answer(dev, seq, msg),
        }),
    );
    let mut s = connect(stream).await;
    let start = Instant::now();
    let e = bounded(s.command(HostMessage::Stop)).await.unwrap_err();
    assert_eq!(start.elapsed(), Duration::ZERO);
    assert_eq!(log.count("stop"), 3);
    assert_eq!(log.count("ping"), 3, "one Ping after each lost Ack");
    assert!(
        e.to_string().contains(
            "; 3 attempt(s) ended early: a ping sent after the request was answered, so the \
             reply had been lost on the way"
        ),
        "{e}"
    );
    assert!(s.device_waiting(), "the device waits after the lost Ack");
}
