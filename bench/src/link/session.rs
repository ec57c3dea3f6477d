//! A session with one device: handshake, configuration, requests matched to their
//! replies, heartbeats and link supervision.
//!
//! Time: the device's clock is the experiment's. The session tracks the latest
//! device time seen in telemetry, events and status replies, and sends a heartbeat
//! every [`SessionOptions::heartbeat_device`] of device time (so the firmware's
//! watchdog is fed however fast the device runs) and at least every
//! [`SessionOptions::heartbeat_wall`] of wall time. Wall-clock limits are only for a
//! reply to arrive and for a link that falls silent; both are generous.
use std::collections::VecDeque;
use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use bytes::BytesMut;
use hopbench_protocol::{
    Config, Decoded, DeviceMessage, EncodeError, FrameError, HostMessage, Limits, LinkCounters,
    NackReason, Phase, Status, PROTOCOL_VERSION, SCHEMA_FINGERPRINT,
};
use tokio::io::{AsyncReadExt, AsyncWriteExt, ReadHalf, WriteHalf};
use tokio::time::Instant;
use tokio_util::codec::{Decoder as _, Encoder as _};

use hopbench_protocol::sync;

use crate::link::codec::{CodecError, FrameCodec};
use crate::link::transport::{BoxStream, ByteStream};
use hopbench_recording::RunMetadata;

/// Timing of a session.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionOptions {
    /// Wall time a request waits for its reply before it is sent again.
    pub reply_timeout: Duration,
    /// How many times a request is sent before the session gives up.
    pub attempts: u32,
    /// Wall time without a single byte from the device after which the link counts
    /// as lost.
    pub link_silence: Duration,
    /// Device time between heartbeats.
    pub heartbeat_device: Duration,
    /// Wall time between heartbeats when the device's clock does not advance.
    pub heartbeat_wall: Duration,
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self {
            reply_timeout: Duration::from_millis(1000),
            attempts: 3,
            link_silence: Duration::from_secs(5),
            heartbeat_device: Duration::from_millis(25),
            heartbeat_wall: Duration::from_millis(100),
        }
    }
}

/// The text of [`SessionError::VersionMismatch`]: only what is known about the
/// device (a refused Hello tells neither its version nor its fingerprint, frames of
/// another version tell no fingerprint).
fn mismatch_message(
    device_version: Option<u16>,
    device_fingerprint: Option<u32>,
    host_version: u16,
    host_fingerprint: u32,
) -> String {
    let device = match (device_version, device_fingerprint) {
        (Some(v), Some(f)) => {
            format!("the device speaks protocol version {v} with schema fingerprint {f:#010x}")
        }
        (Some(v), None) => {
            format!("the device speaks protocol version {v} (its schema fingerprint is unknown)")
        }
        (None, _) => format!("the device refused protocol version {host_version}"),
    };
    format!(
        "protocol mismatch: {device}, this host speaks version {host_version} with \
         fingerprint {host_fingerprint:#010x}; flash firmware and host from the same release"
    )
}

/// Why a session operation failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SessionError {
    /// The device speaks another protocol (or refused this host's).
    #[error("{}", mismatch_message(*device_version, *device_fingerprint, *host_version, *host_fingerprint))]
    VersionMismatch {
        /// The device's version (None when it refused the Hello without saying its own).
        device_version: Option<u16>,
        /// The device's fingerprint (None when it sent no HelloAck of its own).
        device_fingerprint: Option<u32>,
        /// This host's version.
        host_version: u16,
        /// This host's fingerprint.
        host_fingerprint: u32,
    },
    /// The link ended (EOF, I/O error, unplug).
    #[error("device disconnected: {0}")]
    Disconnected(#[source] Disconnect),
    /// No byte arrived for the link-silence timeout.
    #[error("no data from the device for {0:?}")]
    LinkSilent(Duration),
    /// A request got no reply after every attempt: the request or its reply was lost.
    #[error(
        "no reply to {request}: sent {attempts} time(s) (sequence numbers {}), waiting \
         {timeout:?} each, and its {} never came{detail}",
        join_seqs(seqs),
        awaited_reply(request)
    )]
    NoReply {
        /// The request.
        request: &'static str,
        /// Attempts made.
        attempts: u32,
        /// Wait per attempt.
        timeout: Duration,
        /// The sequence number of each attempt, in order.
        seqs: Vec<u32>,
        /// What was received meanwhile, if it explains the silence.
        detail: String,
    },
    /// The device refused a request.
    #[error("device refused {request}: {}", reason.name())]
    Nack {
        /// The request.
        request: &'static str,
        /// Why.
        reason: NackReason,
    },
    /// A reply of the wrong kind arrived for a request.
    #[error("unexpected reply to {request}: {got}")]
    UnexpectedReply {
        /// The request.
        request: &'static str,
        /// What came.
        got: String,
    },
    /// The device rebooted: its sequence numbers started again, its handshake and
    /// configuration are gone and the motor coasts. [`Session::ensure_idle`] (the start
    /// of every experiment) re-runs both; an experiment it interrupted is lost.
    #[error(
        "device reset: its frame sequence numbers restarted (frame {seq} after {last_seq}); \
         the handshake and configuration are gone and the motor coasts"
    )]
    DeviceReset {
        /// The device's last sequence number before the reset.
        last_seq: u32,
        /// The first one after it.
        seq: u32,
    },
    /// A message could not be framed (a bug).
    #[error("cannot send a message: {0}")]
    Encode(#[source] EncodeError),
}

fn join_seqs(seqs: &[u32]) -> String {
    let s: Vec<String> = seqs.iter().map(|s| s.to_string()).collect();
    s.join(", ")
}

/// The reply the request named `request` waits for.
fn awaited_reply(request: &str) -> &'static str {
    match request {
        "hello" => "hello_ack",
        "ping" => "pong",
        "get_status" => "status",
        _ => "ack",
    }
}

/// Why the link to the device ended; kept by the session and reported by every
/// later call.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Disconnect {
    /// The device closed its end (EOF).
    #[error("end of stream (device closed the link)")]
    EndOfStream,
    /// Reading from the link failed.
    #[error("read failed: {0}")]
    Read(#[source] LinkIoError),
    /// Writing to the link failed.
    #[error("write failed: {0}")]
    Write(#[source] LinkIoError),
    /// The device took no bytes for this long.
    #[error("the device accepted no bytes for {0:?}")]
    WriteStalled(Duration),
    /// No byte arrived for this long.
    #[error("no data for {0:?}")]
    Silent(Duration),
}

/// An I/O error of the link, shared by the copies of the error that report it, and
/// compared by its kind and message.
#[derive(Debug, Clone)]
pub struct LinkIoError(Arc<std::io::Error>);

impl LinkIoError {
    /// The I/O error.
    pub fn get(&self) -> &std::io::Error {
        &self.0
    }
}

impl From<std::io::Error> for LinkIoError {
    fn from(e: std::io::Error) -> Self {
        LinkIoError(Arc::new(e))
    }
}

impl std::fmt::Display for LinkIoError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

impl std::error::Error for LinkIoError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        self.0.source()
    }
}

impl PartialEq for LinkIoError {
    fn eq(&self, other: &Self) -> bool {
        self.0.kind() == other.0.kind() && self.0.to_string() == other.0.to_string()
    }
}

/// What the device said about itself in the handshake.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceInfo {
    /// Protocol version.
    pub protocol_version: u16,
    /// Schema fingerprint.
    pub schema_fingerprint: u32,
    /// Firmware version.
    pub firmware_version: String,
    /// Firmware build id.
    pub build_id: String,
    /// Device id.
    pub device_id: [u8; 16],
    /// Control period, µs.
    pub sample_time_us: u32,
    /// Hard limits.
    pub limits: Limits,
}

impl DeviceInfo {
    /// The facts the device configuration depends on
    /// ([`hopbench_model::experiment::device_config`]).
    pub fn facts(&self) -> hopbench_model::experiment::DeviceFacts {
        hopbench_model::experiment::DeviceFacts {
            sample_time_us: self.sample_time_us,
            limits: self.limits,
        }
    }

    /// The device id as lower-case hex.
    pub fn device_id_hex(&self) -> String {
        self.device_id.iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// What [`Session::drain_until`] read and dropped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Drained {
    /// Telemetry samples.
    pub samples: u64,
    /// Frames of every kind.
    pub frames: u64,
    /// Whether the interrupt ended it (else the deadline did).
    pub interrupted: bool,
}

impl Drained {
    fn count(&mut self, m: &DeviceMessage) {
        self.frames += 1;
        if let DeviceMessage::Telemetry(b) = m {
            self.samples += b.samples.len() as u64;
        }
    }
}

/// Counts samples missing from a telemetry stream by their indices.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SampleGaps {
    next: Option<u32>,
    decimation: u32,
    /// Samples received.
    pub received: u64,
    /// Samples missing between those received.
    pub lost: u64,
}

impl SampleGaps {
    /// A tracker for samples `decimation` ticks apart.
    pub fn new(decimation: u32) -> Self {
        Self {
            decimation: decimation.max(1),
            ..Self::default()
        }
    }

    /// Observes one sample index; returns how many samples before it are missing.
    pub fn observe(&mut self, index: u32) -> u64 {
        self.received += 1;
        let lost = match self.next {
            Some(next) => {
                let d = index.wrapping_sub(next);
                if d < (1 << 30) {
                    (d / self.decimation) as u64
                } else {
                    0 // repeated or older sample: not a gap
                }
            }
            None => 0,
        };
        self.next = Some(index.wrapping_add(self.decimation));
        self.lost += lost;
        lost
    }
}

/// An open session with a device that passed the handshake.
pub struct Session {
    reader: ReadHalf<BoxStream>,
    writer: WriteHalf<BoxStream>,
    rbuf: BytesMut,
    wbuf: BytesMut,
    codec: FrameCodec,
    next_seq: u32,
    info: DeviceInfo,
    config: Option<Config>,
    controller_kind: &'static str,
    pending: VecDeque<DeviceMessage>,
    device_time_us: u64,
    last_heartbeat_device_us: u64,
    last_send: Instant,
    last_receive: Instant,
    closed: Option<Disconnect>,
    epoch_ns: u64,
    options: SessionOptions,
    stray_replies: u64,
    last_wrong_version: Option<u8>,
    /// A piece (a frame or a rejected one) was read: the first may be the tail of a
    /// frame the device sent before the link opened.
    piece_seen: bool,
    /// The first piece was rejected as of another version: a cut frame, not a
    /// device of another protocol.
    first_piece_wrong_version: bool,
    /// An event or a reply was handed out and nothing has been sent since: the
    /// device (a mock running flat out) waits for our next bytes.
    owe_answer: bool,
    /// Sequence number of the last valid device frame, once one arrived.
    last_device_seq: Option<u32>,
    /// Device frames received twice (same sequence number as the one before), dropped.
    duplicates: u32,
    /// Sends nothing unasked (no heartbeats, no answers at sync points): the host
    /// goes quiet, to watch the device's watchdog ([`Session::set_quiet`]).
    quiet: bool,
}

/// Pings a request sends at most per attempt, each after a frame the host could not
/// read, to learn from the order of the device's answers whether the reply was lost.
const PROBES_PER_ATTEMPT: usize = 3;

/// One piece of the device's byte stream, as [`Session::read_piece`] returns it
/// (moved out at once, so the frame is not boxed).
#[allow(clippy::large_enum_variant)]
enum Piece {
    /// A frame that passed every check.
    Frame(Decoded<DeviceMessage>),
    /// A frame that was rejected (counted in the codec's counters).
    Rejected,
    /// The deadline passed (or the caller's interrupt completed) first.
    Deadline,
}

fn wall_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

fn message_time_us(msg: &DeviceMessage) -> Option<u64> {
    match msg {
        DeviceMessage::Telemetry(b) => b.samples.last().map(|s| s.time_us),
        DeviceMessage::Event(e) => Some(e.time_us),
        DeviceMessage::Status(s) => Some(s.time_us),
        _ => None,
    }
}

/// The sequence number a reply answers, if the message is a reply.
fn reply_seq(msg: &DeviceMessage) -> Option<u32> {
    match msg {
        DeviceMessage::HelloAck(h) => Some(h.seq),
        DeviceMessage::Pong { seq, .. }
        | DeviceMessage::Ack { seq }
        | DeviceMessage::Nack { seq, .. } => Some(*seq),
        DeviceMessage::Status(s) => Some(s.seq),
        DeviceMessage::Telemetry(_) | DeviceMessage::Event(_) => None,
    }
}

impl Session {
    /// Opens a session over `stream`: Hello (protocol version and schema
    /// fingerprint must match), then a Status to align the device's clock with the
    /// host's wall clock.
    pub async fn connect(
        stream: impl ByteStream + 'static,
        options: SessionOptions,
    ) -> Result<Self, SessionError> {
        let stream: BoxStream = Box::new(stream);
        let (reader, writer) = tokio::io::split(stream);
        let now = Instant::now();
        let mut s = Session {
            reader,
            writer,
            rbuf: BytesMut::with_capacity(64 * 1024),
            wbuf: BytesMut::with_capacity(1024),
            codec: FrameCodec::new(),
            next_seq: 1,
            info: DeviceInfo {
                protocol_version: 0,
                schema_fingerprint: 0,
                firmware_version: String::new(),
                build_id: String::new(),
                device_id: [0; 16],
                sample_time_us: 0,
                limits: Limits {
                    supply_voltage_v: 0.0,
                    supply_current_a: 0.0,
                    max_speed_rad_s: 0.0,
                    max_current_a: 0.0,
                },
            },
            config: None,
            controller_kind: "",
            pending: VecDeque::new(),
            device_time_us: 0,
            last_heartbeat_device_us: 0,
            last_send: now,
            last_receive: now,
            closed: None,
            epoch_ns: 0,
            options,
            stray_replies: 0,
            last_wrong_version: None,
            piece_seen: false,
            first_piece_wrong_version: false,
            owe_answer: false,
            last_device_seq: None,
            duplicates: 0,
            quiet: false,
        };
        s.handshake().await?;
        Ok(s)
    }

    async fn handshake(&mut self) -> Result<(), SessionError> {
        let hello = HostMessage::Hello {
            protocol_version: PROTOCOL_VERSION as u16,
        };
        let mismatch = |device_version, device_fingerprint| SessionError::VersionMismatch {
            device_version,
            device_fingerprint,
            host_version: PROTOCOL_VERSION as u16,
            host_fingerprint: SCHEMA_FINGERPRINT,
        };
        let reply = match self.request(hello).await {
            Ok(r) => r,
            Err(SessionError::NoReply { .. })
                if self.codec.counters().wrong_version
                    > u32::from(self.first_piece_wrong_version) =>
            {
                return Err(mismatch(self.last_wrong_version.map(|v| v as u16), None));
            }
            Err(e) => return Err(e),
        };
        match reply {
            DeviceMessage::HelloAck(h) => {
                if h.protocol_version != PROTOCOL_VERSION as u16
                    || h.schema_fingerprint != SCHEMA_FINGERPRINT
                {
                    return Err(mismatch(
                        Some(h.protocol_version),
                        Some(h.schema_fingerprint),
                    ));
                }
                self.info = DeviceInfo {
                    protocol_version: h.protocol_version,
                    schema_fingerprint: h.schema_fingerprint,
                    firmware_version: h.firmware_version.as_str().to_string(),
                    build_id: h.build_id.as_str().to_string(),
                    device_id: h.device_id,
                    sample_time_us: h.sample_time_us,
                    limits: h.limits,
                };
            }
            DeviceMessage::Nack {
                reason: NackReason::VersionMismatch,
                ..
            } => return Err(mismatch(None, None)),
            DeviceMessage::Nack { reason, .. } => {
                return Err(SessionError::Nack {
                    request: "hello",
                    reason,
                })
            }
            other => {
                return Err(SessionError::UnexpectedReply {
                    request: "hello",
                    got: format!("{other:?}"),
                })
            }
        }
        let before = wall_ns();
        let status = self.status().await?;
        let after = wall_ns();
        // The Status left the device between the two wall-clock readings.
        let host_ns = before / 2 + after / 2;
        self.epoch_ns = host_ns.saturating_sub(status.time_us.saturating_mul(1000));
        self.discard_pending();
        Ok(())
    }

    /// The timing this session runs with.
    pub fn options(&self) -> &SessionOptions {
        &self.options
    }

    /// The device's identity from the handshake.
    pub fn info(&self) -> &DeviceInfo {
        &self.info
    }

    /// The configuration last accepted by the device, if any.
    pub fn config(&self) -> Option<&Config> {
        self.config.as_ref()
    }

    /// Host wall-clock time at device time 0, ns since the Unix epoch.
    pub fn epoch_ns(&self) -> u64 {
        self.epoch_ns
    }

    /// Latest device time seen, µs.
    pub fn device_time_us(&self) -> u64 {
        self.device_time_us
    }

    /// Host-side link counters (frames received, rejected by cause, gaps, sent).
    pub fn counters(&self) -> &LinkCounters {
        self.codec.counters()
    }

    /// Device frames that arrived twice and were dropped (the copy carries the
    /// sequence number of the frame just before it).
    pub fn duplicates(&self) -> u32 {
        self.duplicates
    }

    /// The host-side link record at device time `time_us`: the codec's counters and
    /// the duplicates dropped.
    pub fn link_record(&self, time_us: u64) -> hopbench_recording::LinkRecord {
        hopbench_recording::LinkRecord {
            duplicates: self.duplicates,
            ..hopbench_recording::LinkRecord::from_counters(time_us, self.codec.counters())
        }
    }

    /// Re-runs the handshake and sends the configuration last accepted again, after a
    /// [`SessionError::DeviceReset`].
    pub async fn recover(&mut self) -> Result<(), SessionError> {
        self.pending.clear();
        self.owe_answer = false;
        self.handshake().await?;
        if let Some(config) = self.config {
            self.configure(config).await?;
        }
        Ok(())
    }

    /// Replies that matched no outstanding request (late answers to retried
    /// requests, heartbeat Acks are not counted).
    pub fn stray_replies(&self) -> u64 {
        self.stray_replies
    }

    /// Why the link ended, if it did.
    pub fn closed(&self) -> Option<&Disconnect> {
        self.closed.as_ref()
    }

    /// Takes one message received while waiting for a reply, if any, without
    /// waiting.
    pub fn take_pending(&mut self) -> Option<DeviceMessage> {
        self.pending.pop_front()
    }

    /// Drops messages received but not yet read (e.g. idle telemetry before an
    /// experiment starts).
    pub fn discard_pending(&mut self) {
        self.pending.clear();
    }

    /// Goes quiet (true): from now on the session sends nothing it is not asked to,
    /// neither heartbeats nor answers at sync points, so the device's watchdog sees
    /// a silent host (a mock running flat out goes on after each sync point's
    /// timeout, up to its lead). False resumes both.
    pub fn set_quiet(&mut self, quiet: bool) {
        self.quiet = quiet;
    }

    /// Whether the device (a mock running flat out) is waiting for this host's
    /// next frame: the last message handed out was an event, a checkpoint sample or
    /// a reply, and nothing was sent since. Decisions taken now (a deadline that
    /// passed) land on a tick fixed by the device's history.
    pub fn device_waiting(&self) -> bool {
        self.owe_answer
    }

    /// Metadata for a recording made in this session.
    pub fn run_metadata(&self) -> RunMetadata {
        let controller = self
            .config
            .map(|c| {
                serde_json::json!({
                    "k1": c.k1,
                    "k2": c.k2,
                    "g": c.g,
                    "ki": c.ki,
                    "sample_time_s": c.sample_time_us as f64 * 1e-6,
                    "max_speed_rad_s": c.max_speed_rad_s,
                    "max_voltage_v": c.max_voltage_v,
                    "max_current_a": c.max_current_a,
                    "telemetry_decimation": c.telemetry_decimation,
                    "watchdog_timeout_ms": c.watchdog_timeout_ms,
                })
                .to_string()
            })
            .unwrap_or_else(|| "null".into());
        let controller_gains = self
            .config
            .map(|c| serde_json::json!({"k1": c.k1, "k2": c.k2, "g": c.g, "ki": c.ki}).to_string())
            .unwrap_or_else(|| "null".into());
        RunMetadata {
            host_version: env!("CARGO_PKG_VERSION").to_string(),
            firmware_version: self.info.firmware_version.clone(),
            build_id: self.info.build_id.clone(),
            device_id: self.info.device_id_hex(),
            protocol_version: self.info.protocol_version.to_string(),
            schema_fingerprint: format!("{:#010x}", self.info.schema_fingerprint),
            controller,
            controller_kind: self.controller_kind.to_string(),
            controller_gains,
        }
    }

    async fn send(&mut self, msg: &HostMessage) -> Result<u32, SessionError> {
        if let Some(reason) = &self.closed {
            return Err(SessionError::Disconnected(reason.clone()));
        }
        let seq = self.next_seq;
        self.next_seq = self.next_seq.wrapping_add(1);
        self.wbuf.clear();
        match self.codec.encode((seq, msg), &mut self.wbuf) {
            Ok(()) => {}
            Err(CodecError::Encode(e)) => return Err(SessionError::Encode(e)),
            Err(CodecError::Io(e)) => return Err(self.close(Disconnect::Write(e.into()))),
        }
        let write = async {
            self.writer.write_all(&self.wbuf).await?;
            self.writer.flush().await
        };
        match tokio::time::timeout(self.options.link_silence, write).await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(self.close(Disconnect::Write(e.into()))),
            Err(_) => return Err(self.close(Disconnect::WriteStalled(self.options.link_silence))),
        }
        self.last_send = Instant::now();
        if matches!(msg, HostMessage::Heartbeat) {
            // A Heartbeat ends no sync point: a device waiting there still waits.
            self.last_heartbeat_device_us = self.device_time_us;
        } else {
            self.owe_answer = false;
        }
        Ok(seq)
    }

    fn close(&mut self, reason: Disconnect) -> SessionError {
        self.closed.get_or_insert(reason.clone());
        SessionError::Disconnected(reason)
    }

    async fn heartbeat_if_due(&mut self) -> Result<(), SessionError> {
        if self.quiet {
            return Ok(());
        }
        let device_due = self
            .device_time_us
            .saturating_sub(self.last_heartbeat_device_us)
            >= self.options.heartbeat_device.as_micros() as u64;
        if device_due || self.last_send.elapsed() >= self.options.heartbeat_wall {
            self.send(&HostMessage::Heartbeat).await?;
        }
        Ok(())
    }

    /// Reads the next valid frame, or `None` at `deadline`. Rejected frames are
    /// counted and skipped; heartbeats go out as due.
    async fn read_frame(
        &mut self,
        deadline: Option<Instant>,
    ) -> Result<Option<Decoded<DeviceMessage>>, SessionError> {
        self.read_frame_or(deadline, None, &mut std::future::pending::<()>())
            .await
    }

    /// [`Session::read_frame`] that also returns `None` as soon as `interrupt`
    /// completes (only while waiting for bytes, never inside a write, so the stream
    /// stays whole) and, with `pause`, waits that long after each read so that bytes
    /// gather in the system's buffer and are taken in few reads.
    async fn read_frame_or<F: Future<Output = ()> + Unpin>(
        &mut self,
        deadline: Option<Instant>,
        pause: Option<Duration>,
        interrupt: &mut F,
    ) -> Result<Option<Decoded<DeviceMessage>>, SessionError> {
        loop {
            match self.read_piece_or(deadline, pause, interrupt).await? {
                Piece::Frame(frame) => return Ok(Some(frame)),
                Piece::Rejected => {}
                Piece::Deadline => return Ok(None),
            }
        }
    }

    /// Reads the next piece of the device's stream: a valid frame, a rejected one
    /// (counted), or `deadline`. Heartbeats go out as due.
    async fn read_piece(&mut self, deadline: Option<Instant>) -> Result<Piece, SessionError> {
        self.read_piece_or(deadline, None, &mut std::future::pending::<()>())
            .await
    }

    /// [`Session::read_piece`] that also ends as at its deadline when `interrupt`
    /// completes, and waits `pause` after each read (as [`Session::read_frame_or`]).
    async fn read_piece_or<F: Future<Output = ()> + Unpin>(
        &mut self,
        deadline: Option<Instant>,
        pause: Option<Duration>,
        interrupt: &mut F,
    ) -> Result<Piece, SessionError> {
        loop {
            match self.codec.decode(&mut self.rbuf) {
                Ok(Some(Ok(frame))) => {
                    if let Some(last) = self.last_device_seq {
                        let back = last.wrapping_sub(frame.seq);
                        if back == 0 {
                            // The same frame again: drop the copy.
                            self.duplicates = self.duplicates.wrapping_add(1);
                            continue;
                        }
                        if back < 1 << 30 {
                            // Numbers start again only when the device rebooted.
                            self.last_device_seq = Some(frame.seq);
                            self.device_time_us = message_time_us(&frame.message).unwrap_or(0);
                            self.last_heartbeat_device_us = 0;
                            self.pending.clear();
                            self.owe_answer = true;
                            return Err(SessionError::DeviceReset {
                                last_seq: last,
                                seq: frame.seq,
                            });
                        }
                    }
                    self.last_device_seq = Some(frame.seq);
                    self.piece_seen = true;
                    if let Some(t) = message_time_us(&frame.message) {
                        self.device_time_us = self.device_time_us.max(t);
                    }
                    if matches!(frame.message, DeviceMessage::Telemetry(_)) {
                        self.heartbeat_if_due().await?;
                    }
                    return Ok(Piece::Frame(frame));
                }
                Ok(Some(Err(e))) => {
                    let first = !std::mem::replace(&mut self.piece_seen, true);
                    if let FrameError::WrongVersion { got } = e {
                        if first {
                            // Most likely the tail of a frame sent before the link
                            // opened, cut anywhere: not the device's version.
                            self.first_piece_wrong_version = true;
                        } else {
                            self.last_wrong_version = Some(got);
                        }
                    }
                    // The lost frame may have been one the device waits to see
                    // answered.
                    self.owe_answer = true;
                    return Ok(Piece::Rejected);
                }
                Ok(None) => {}
                Err(e) => return Err(self.close(Disconnect::Read(e.into()))),
            }
            if let Some(reason) = &self.closed {
                return Err(SessionError::Disconnected(reason.clone()));
            }
            // A quiet session sends no heartbeat, so none is a reason to wake (the
            // last send stays in the past, and waking for it would spin).
            let hb_at = (!self.quiet).then(|| self.last_send + self.options.heartbeat_wall);
            let silent_at = self.last_receive + self.options.link_silence;
            let wake = [deadline, hb_at]
                .into_iter()
                .flatten()
                .fold(silent_at, Instant::min);
            if self.rbuf.capacity() - self.rbuf.len() < 4096 {
                self.rbuf.reserve(64 * 1024);
            }
            tokio::select! {
                r = self.reader.read_buf(&mut self.rbuf) => match r {
                    Ok(0) => return Err(self.close(Disconnect::EndOfStream)),
                    Ok(_) => {
                        self.last_receive = Instant::now();
                        if let Some(pause) = pause {
                            let until = (self.last_receive + pause).min(wake);
                            tokio::select! {
                                _ = tokio::time::sleep_until(until) => {}
                                _ = &mut *interrupt => return Ok(Piece::Deadline),
                            }
                        }
                    }
                    Err(e) => return Err(self.close(Disconnect::Read(e.into()))),
                },
                _ = &mut *interrupt => return Ok(Piece::Deadline),
                _ = tokio::time::sleep_until(wake) => {
                    let now = Instant::now();
                    if now >= silent_at {
                        let d = self.options.link_silence;
                        self.closed.get_or_insert(Disconnect::Silent(d));
                        return Err(SessionError::LinkSilent(d));
                    }
                    if deadline.is_some_and(|d| now >= d) {
                        return Ok(Piece::Deadline);
                    }
                    self.heartbeat_if_due().await?;
                }
            }
        }
    }

    /// The next message from the device (telemetry, event, or a reply nobody waits
    /// for), first those received while waiting for replies.
    pub async fn next_message(&mut self) -> Result<DeviceMessage, SessionError> {
        if let Some(m) = self.pending.pop_front() {
            // Received while a request was out: the request itself answered it.
            return Ok(m);
        }
        if self.owe_answer && !self.quiet {
            // A device waiting at a sync point goes on at this frame; the nonce
            // says up to which device frame this host has read.
            let nonce = self.last_device_seq.unwrap_or(0);
            self.send(&HostMessage::Ping { nonce }).await?;
        }
        loop {
            let frame = self
                .read_frame(None)
                .await?
                .expect("no deadline: read_frame returns a frame or an error");
            if reply_seq(&frame.message).is_some() {
                // Acks of heartbeats and late replies: nothing waits for them.
                continue;
            }
            return Ok(self.handed_out(frame.message));
        }
    }

    /// Reads and drops everything the device sends (telemetry, events, stray
    /// replies) until `deadline` or until `interrupt` completes, whichever comes
    /// first; heartbeats go out as due. For a holder of the device with nothing to
    /// do: a board's transmit buffer never fills, so none of its telemetry is lost,
    /// and messages kept while a request waited are dropped, so memory stays flat.
    ///
    /// `pause` is waited after each read, so that a device streaming at 2 kHz is
    /// read in a few large reads per second rather than one per frame (it must stay
    /// well below the time the device's buffer and the system's fill in). Sync
    /// points are not answered: a mock running flat out waits at each one (up to its
    /// own timeout) instead of running idle time flat out.
    ///
    /// Errors: the link ended or fell silent.
    pub async fn drain_until(
        &mut self,
        deadline: Instant,
        pause: Duration,
        interrupt: impl Future<Output = ()>,
    ) -> Result<Drained, SessionError> {
        let fired = std::sync::atomic::AtomicBool::new(false);
        let mut interrupt = std::pin::pin!(async {
            interrupt.await;
            fired.store(true, std::sync::atomic::Ordering::Relaxed);
        });
        let mut drained = Drained::default();
        for m in self.pending.drain(..) {
            drained.count(&m);
        }
        loop {
            match self
                .read_frame_or(Some(deadline), Some(pause), &mut interrupt)
                .await?
            {
                Some(frame) => drained.count(&frame.message),
                None => {
                    drained.interrupted = fired.load(std::sync::atomic::Ordering::Relaxed);
                    return Ok(drained);
                }
            }
        }
    }

    /// Notes that an event goes to the caller, who answers it with a command or,
    /// by calling [`Session::next_message`] again, a heartbeat.
    fn handed_out(&mut self, m: DeviceMessage) -> DeviceMessage {
        let decimation = self.config.map_or(1, |c| c.telemetry_decimation);
        let waits = sync::unsolicited_is_sync_point(&m, decimation);
        if waits {
            self.owe_answer = true;
        }
        m
    }

    /// Sends `msg` and waits for the reply carrying its sequence number, sending it
    /// again (with a new sequence number) after each reply timeout, up to the
    /// configured attempts. After a frame it could not read it sends a Ping; the
    /// device answers in order, so that Ping's answer arriving first shows the reply
    /// was lost, and the attempt ends at once. Telemetry and events received meanwhile are kept for
    /// [`Session::next_message`]. A Nack is returned as a reply, not an error.
    pub async fn request(&mut self, msg: HostMessage) -> Result<DeviceMessage, SessionError> {
        self.request_attempts(msg, self.options.attempts).await
    }

    async fn request_attempts(
        &mut self,
        msg: HostMessage,
        attempts: u32,
    ) -> Result<DeviceMessage, SessionError> {
        let name = msg.name();
        let mut seqs = Vec::with_capacity(attempts.max(1) as usize);
        let mut lost = 0u32;
        for _ in 0..attempts.max(1) {
            let seq = self.send(&msg).await?;
            seqs.push(seq);
            let deadline = Instant::now() + self.options.reply_timeout;
            // Pings sent after frames this host could not read: the device answers
            // in order, so the answer to one of them, with no reply before it, shows
            // the reply was lost.
            let mut probes: Vec<u32> = Vec::new();
            loop {
                let frame = match self.read_piece(Some(deadline)).await? {
                    Piece::Frame(frame) => frame,
                    Piece::Rejected => {
                        if probes.len() < PROBES_PER_ATTEMPT {
                            let nonce = self.last_device_seq.unwrap_or(0);
                            probes.push(self.send(&HostMessage::Ping { nonce }).await?);
                        }
                        continue;
                    }
                    Piece::Deadline => break,
                };
                match reply_seq(&frame.message) {
                    Some(s) if s == seq => {
                        // A frame lost before a probe may have been one the device
                        // waits to see answered, as the reply to a request is.
                        if sync::request_is_sync_point(&msg) || !probes.is_empty() {
                            self.owe_answer = true;
                        }
                        return Ok(frame.message);
                    }
                    Some(s) if probes.contains(&s) => {
                        // The reply went out before this answer and was lost: ask again
                        // now, not at the timeout. A device running flat out waits after
                        // the lost reply; the next frame of this host (the request again,
                        // or what the caller sends) answers it.
                        lost += 1;
                        self.owe_answer = true;
                        break;
                    }
                    Some(_) => {
                        if !matches!(
                            frame.message,
                            DeviceMessage::Ack { .. } | DeviceMessage::Pong { .. }
                        ) {
                            self.stray_replies += 1;
                        }
                    }
                    None => self.pending.push_back(frame.message),
                }
            }
        }
        let c = self.codec.counters();
        let detail = if c.rejected() > 0 {
            format!(
                " ({} frames rejected meanwhile: {} bad CRC, {} bad COBS, {} wrong version)",
                c.rejected(),
                c.bad_crc,
                c.bad_cobs,
                c.wrong_version
            )
        } else {
            String::new()
        };
        let detail = if lost > 0 {
            format!(
                "{detail}; {lost} attempt(s) ended early: a ping sent after the request was \
                 answered, so the reply had been lost on the way"
            )
        } else {
            detail
        };
        Err(SessionError::NoReply {
            request: name,
            attempts: attempts.max(1),
            timeout: self.options.reply_timeout,
            seqs,
            detail,
        })
    }

    /// Sends a command that is answered by Ack or Nack; a Nack is an error.
    pub async fn command(&mut self, msg: HostMessage) -> Result<(), SessionError> {
        self.command_attempts(msg, self.options.attempts).await
    }

    /// Like [`Session::command`], sending at most `attempts` times (1 for commands
    /// that must not be repeated blindly, such as SpinUp and Brake).
    pub async fn command_attempts(
        &mut self,
        msg: HostMessage,
        attempts: u32,
    ) -> Result<(), SessionError> {
        let name = msg.name();
        match self.request_attempts(msg, attempts).await? {
            DeviceMessage::Ack { .. } => Ok(()),
            DeviceMessage::Nack { reason, .. } => Err(SessionError::Nack {
                request: name,
                reason,
            }),
            other => Err(SessionError::UnexpectedReply {
                request: name,
                got: format!("{other:?}"),
            }),
        }
    }

    /// Asks for the device's status.
    pub async fn status(&mut self) -> Result<Status, SessionError> {
        match self.request(HostMessage::GetStatus).await? {
            DeviceMessage::Status(s) => Ok(s),
            DeviceMessage::Nack { reason, .. } => Err(SessionError::Nack {
                request: "get_status",
                reason,
            }),
            other => Err(SessionError::UnexpectedReply {
                request: "get_status",
                got: format!("{other:?}"),
            }),
        }
    }

    /// Sends a configuration; remembered once accepted.
    pub async fn configure(&mut self, config: Config) -> Result<(), SessionError> {
        self.command(HostMessage::Configure(config)).await?;
        self.config = Some(config);
        Ok(())
    }

    /// Sends a configuration made for a controller of `kind` (as
    /// `ControllerSpec::kind_name` names it); recordings name the kind.
    pub async fn configure_controller(
        &mut self,
        config: Config,
        kind: &'static str,
    ) -> Result<(), SessionError> {
        self.configure(config).await?;
        self.controller_kind = kind;
        Ok(())
    }

    /// Brings the device to Idle: clears a latched fault once the flywheel is
    /// still, stops a profile left running by an earlier client. Waits at most
    /// `within` of device time.
    ///
    /// A device that rebooted since ([`SessionError::DeviceReset`]) gets the handshake
    /// and the configuration again first ([`Session::recover`]).
    pub async fn ensure_idle(&mut self, within: Duration) -> Result<Status, SessionError> {
        let start = match self.status().await {
            Err(SessionError::DeviceReset { .. }) => {
                self.recover().await?;
                self.status().await?
            }
            Ok(s) if !s.configured && self.config.is_some() => {
                // Rebooted before this session saw a frame of the new boot.
                self.recover().await?;
                self.status().await?
            }
            r => r?,
        };
        let limit = start.time_us + within.as_micros() as u64;
        let mut status = start;
        let mut stop_sent = false;
        loop {
            match status.phase {
                Phase::Idle => return Ok(status),
                Phase::Fault => match self.command(HostMessage::ClearFault).await {
                    Ok(()) | Err(SessionError::Nack { .. }) => {}
                    Err(e) => return Err(e),
                },
                Phase::SpinUp | Phase::Hold | Phase::Brake | Phase::OpenLoop => {
                    if !stop_sent {
                        match self.command(HostMessage::Stop).await {
                            Ok(()) | Err(SessionError::Nack { .. }) => stop_sent = true,
                            Err(e) => return Err(e),
                        }
                    }
                }
                Phase::Stopping => {}
            }
            if status.time_us > limit {
                return Err(SessionError::UnexpectedReply {
                    request: "stop",
                    got: format!(
                        "device still in phase {} after {within:?} of device time",
                        status.phase.name()
                    ),
                });
            }
            // Let device time pass (telemetry) before asking again.
            let until = self.device_time_us + 20_000;
            while self.device_time_us < until {
                self.next_message().await?;
            }
            self.discard_pending();
            status = self.status().await?;
        }
    }
}

#[cfg(test)]
mod tests;

#[cfg(test)]
mod disconnect_tests {
    use super::*;

    #[tokio::test]
    async fn a_closed_link_is_reported_with_its_cause() {
        // The device's end shut for writing: the host reads the end of the stream.
        let (host, mut dev) = tokio::io::duplex(4096);
        dev.shutdown().await.unwrap();
        let err = Session::connect(host, SessionOptions::default())
            .await
            .err()
            .expect("no device answered");
        assert_eq!(err, SessionError::Disconnected(Disconnect::EndOfStream));
        assert_eq!(
            err.to_string(),
            "device disconnected: end of stream (device closed the link)"
        );
        drop(dev);

        // The device's end gone: the Hello cannot be written, and the I/O error is
        // the source.
        let (host, dev) = tokio::io::duplex(4096);
        drop(dev);
        let err = Session::connect(host, SessionOptions::default())
            .await
            .err()
            .expect("no device answered");
        let SessionError::Disconnected(Disconnect::Write(io)) = &err else {
            panic!("expected a failed write, got {err:?}");
        };
        assert_eq!(io.get().kind(), std::io::ErrorKind::BrokenPipe);
        assert!(err
            .to_string()
            .starts_with("device disconnected: write failed: "));
        let cause = std::error::Error::source(&err).expect("the disconnect");
        assert!(std::error::Error::source(cause).is_some(), "the I/O error");
    }
}
