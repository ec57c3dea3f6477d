//! The mock device: the real firmware library driving the simulated plant, served
//! over any byte stream.
//!
//! Each control period the mock samples the encoder and the current sensor, runs
//! one [`Firmware::tick`], applies the commanded bridge voltage and advances the
//! plant by one period. The device's clock is the tick count, so the experiment's
//! time is the device's whatever the wall clock does:
//!
//! - **Flat out** (default): ticks run as fast as the CPU allows, but the clock
//!   waits for the link. Output is flushed in chunks and a full link blocks the
//!   mock (nothing is dropped because the host is slower), and the mock never runs
//!   more than [`MockOptions::max_lead_us`] of device time past the last bytes it
//!   received, so the firmware's watchdog sees the host exactly as often as the host
//!   sees the device's clock advance. A silent host freezes the device's time.
//!   The clock starts when the first host bytes arrive. The mock also stops at
//!   *sync points* until the host's next frame other than
//!   a Heartbeat: after each event it sends, after answering any request other
//!   than a Heartbeat or a Ping, and after sending the telemetry frame holding a
//!   checkpoint sample (every [`hopbench_protocol::sync::checkpoint_ticks`] ticks). The
//!   session answers each of them with its next command or, if it has none, a
//!   Ping, and takes its time-based decisions only there, so commands take effect
//!   at ticks fixed by the device's own history: with the same seed a run is the
//!   same bit for bit however fast or slow the host is. What the host's Heartbeats
//!   and Pings ask for goes out during the wait (the clock still stopped): a Pong
//!   there tells a host whose reply was lost that it will not come, so it asks again
//!   at once rather than at its wall-clock timeout.
//! - **Real time** (`--realtime`): ticks are paced by the wall clock; the transmit
//!   buffer has the board's size and a full buffer drops telemetry (counted by the
//!   firmware) exactly as the board does.
use std::time::Duration;

use hopbench_firmware::{CurrentSensor, DeviceParams, Encoder, Firmware, MotorDriver, Transmit};
use hopbench_protocol::sync;
use hopbench_protocol::{
    encode_frame, Decoded, Decoder, DeviceMessage, FeedResult, HostMessage, LinkCounters, Phase,
    MAX_FRAME_LEN,
};
use serde::Serialize;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::faults::{FaultConfig, FaultCounts, FaultError, FaultInjector, FrameFate};
use super::plant::{MockParams, Plant, PlantError};
use hopbench_model::params::Params;

/// Transmit buffer of the board's USB CDC stack, bytes (real-time mode).
pub const BOARD_TX_BUFFER: usize = 1024;
/// Output is handed to the link in chunks of about this size (flat out).
const FLUSH_BYTES: usize = 8 * 1024;
/// Most ticks run between two looks at the link (flat out).
const TICKS_PER_BATCH: u32 = 64;
/// Longest wall-clock wait at a sync point (the host answers within microseconds
/// unless the event was lost).
pub const SYNC_TIMEOUT: Duration = Duration::from_millis(100);

/// Identity the mock claims in its HelloAck instead of the real one, to test how a
/// host handles a device of another protocol.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Advertise {
    /// Protocol version to report.
    pub protocol_version: Option<u16>,
    /// Schema fingerprint to report.
    pub schema_fingerprint: Option<u32>,
}

/// How the mock runs.
#[derive(Debug, Clone, PartialEq)]
pub struct MockOptions {
    /// Pace ticks by the wall clock instead of running flat out.
    pub realtime: bool,
    /// Real time: the transmit buffer, bytes (`None`: the board's). A buffer far
    /// larger than the board's lets a test pace the device by the wall clock without
    /// a busy host losing telemetry to it.
    pub tx_buffer: Option<usize>,
    /// Flat out: most device time run past the last bytes received from the host, µs.
    /// Must stay below the watchdog timeout the host configures.
    pub max_lead_us: u64,
    /// Link faults to inject.
    pub faults: FaultConfig,
    /// HelloAck fields to misreport.
    pub advertise: Advertise,
}

impl Default for MockOptions {
    fn default() -> Self {
        Self {
            realtime: false,
            tx_buffer: None,
            max_lead_us: 100_000,
            faults: FaultConfig::default(),
            advertise: Advertise::default(),
        }
    }
}

/// Why the mock could not start.
#[derive(Debug, thiserror::Error)]
pub enum MockError {
    /// Bad plant parameters.
    #[error(transparent)]
    Plant(#[from] PlantError),
    /// Bad fault options.
    #[error(transparent)]
    Faults(#[from] FaultError),
    /// Parameters that do not fit the device.
    #[error("mock device: {0}")]
    Params(String),
}

/// How a served connection ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MockExit {
    /// The host closed its end.
    HostClosed,
    /// The injected disconnect fired.
    Disconnected,
    /// The shutdown signal arrived.
    Shutdown,
}

/// What the mock did, for its summary line and tests.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MockSummary {
    /// How it ended.
    pub exit: MockExit,
    /// Control ticks run.
    pub ticks: u64,
    /// Device time at the end, µs.
    pub time_us: u64,
    /// The firmware's link counters.
    pub link: LinkCounters,
    /// What the fault injector did.
    pub faults: FaultCounts,
}

/// The firmware's transmit side: a bounded byte queue with fault injection.
struct TxQueue {
    buf: Vec<u8>,
    capacity: usize,
    faults: FaultInjector,
    pending: Option<FrameFate>,
    advertise: Advertise,
    disconnected: bool,
    /// Faults act from the first byte a host sends on: a PTY mock streams idle
    /// telemetry before any client opens it, and that does not count.
    armed: bool,
    /// An event was queued since the last flush: a sync point (flat out).
    urgent: bool,
    /// A checkpoint sample was taken and its telemetry frame is not sent yet.
    checkpoint: bool,
    /// Sequence number of the last frame queued.
    last_seq: u32,
    /// Sequence number of the last frame queued that makes a sync point (an event,
    /// the checkpoint's telemetry, the reply to a request that makes one) since the
    /// device last waited: what a Ping must have seen to end the wait. Frames queued
    /// after it (a Heartbeat's Ack) need not have been read.
    trigger_seq: Option<u32>,
    /// Host requests that make sync points whose replies are not sent yet.
    sync_requests: Vec<u32>,
    /// Sequence number of the frame that made the current sync point: a Ping
    /// answers the sync point only if its nonce is at least this (the host has
    /// read that frame), so a late Ping cannot end a later one.
    sync_seq: Option<u32>,
}

impl TxQueue {
    fn patch_hello(&self, frame: &[u8]) -> Option<Vec<u8>> {
        let FeedResult::Frame { frame, .. } = Decoder::new().feed::<DeviceMessage>(frame) else {
            return None;
        };
        let (seq, msg) = (frame.seq, frame.message);
        let DeviceMessage::HelloAck(mut ack) = msg else {
            return None;
        };
        if let Some(v) = self.advertise.protocol_version {
            ack.protocol_version = v;
        }
        if let Some(f) = self.advertise.schema_fingerprint {
            ack.schema_fingerprint = f;
        }
        let mut out = [0u8; MAX_FRAME_LEN];
        let len = encode_frame(seq, &DeviceMessage::HelloAck(ack), &mut out).ok()?;
        Some(out[..len].to_vec())
    }
}

impl Transmit for TxQueue {
    fn free(&self) -> usize {
        self.capacity.saturating_sub(self.buf.len())
    }

    fn send(&mut self, frame: &[u8]) -> bool {
        if frame.len() > self.free() {
            return false;
        }
        if self.disconnected {
            // The cable is out: the firmware keeps writing into the void.
            return true;
        }
        let patched = if self.advertise != Advertise::default() {
            self.patch_hello(frame)
        } else {
            None
        };
        let frame = patched.as_deref().unwrap_or(frame);
        if !self.armed {
            self.checkpoint = false;
            self.buf.extend_from_slice(frame);
            return true;
        }
        let head = frame_head(frame);
        if let Some((seq, _)) = head {
            self.last_seq = seq;
        }
        match head {
            Some((seq, EVENT_TAG)) => {
                self.urgent = true;
                self.trigger_seq = Some(seq);
            }
            Some((seq, TELEMETRY_TAG)) if self.checkpoint => {
                self.checkpoint = false;
                self.urgent = true;
                self.trigger_seq = Some(seq);
            }
            Some((seq, _)) if !self.sync_requests.is_empty() => {
                if let FeedResult::Frame { frame: reply, .. } =
                    Decoder::new().feed::<DeviceMessage>(frame)
                {
                    let answered = reply_seq(&reply.message);
                    if let Some(i) = self.sync_requests.iter().position(|&r| Some(r) == answered) {
                        self.sync_requests.swap_remove(i);
                        self.trigger_seq = Some(seq);
                    }
                }
            }
            _ => {}
        }
        match self.faults.apply(frame, &mut self.buf) {
            FrameFate::Send => {}
            FrameFate::Disconnect => {
                self.disconnected = true;
                self.pending = Some(FrameFate::Disconnect);
            }
            fate => {
                if self.pending.is_none() {
                    self.pending = Some(fate);
                }
            }
        }
        true
    }
}

/// The bridge command the firmware set during a tick.
struct Bridge {
    volts: f32,
    enabled: bool,
}

impl MotorDriver for Bridge {
    fn set_voltage(&mut self, volts: f32) {
        self.volts = volts;
    }
    fn set_enabled(&mut self, enabled: bool) {
        self.enabled = enabled;
    }
}

/// The encoder count latched at the start of a tick.
struct EncoderReading(i32);

impl Encoder for EncoderReading {
    fn count(&mut self) -> i32 {
        self.0
    }
}

/// The current-sensor conversion made at the start of a tick.
struct CurrentReading(f32);

impl CurrentSensor for CurrentReading {
    fn current_a(&mut self) -> f32 {
        self.0
    }
}

/// The plant's true state at one tick, before the tick's sensor readings: what the
/// recording only sees through the encoder and the current sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthSample {
    /// Device time of the tick, µs (the time its telemetry sample carries).
    pub time_us: u64,
    /// True flywheel speed, rad/s.
    pub speed_rad_s: f64,
    /// True winding current, A.
    pub current_a: f64,
}

/// Where a mock logs its plant's true state, tick by tick (see
/// [`MockDevice::log_truth`]).
pub type TruthLog = std::sync::Arc<std::sync::Mutex<Vec<TruthSample>>>;

/// The wiring faults of the `[mock]` table, applied between the plant and the
/// firmware (at the sensors' and the bridge's edge, outside the plant's step).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Wiring {
    encoder_swapped: bool,
    motor_leads_swapped: bool,
    current_sensor_reversed: bool,
}

/// The firmware and the plant, stepped together.
pub struct MockDevice {
    firmware: Firmware,
    /// What the firmware boots with (again, at an injected reset).
    device_params: DeviceParams,
    /// The tick at which the injected reset happens, if one is due.
    reset_at_tick: Option<u64>,
    /// Host bytes after the last delimiter, held back while requests are being
    /// dropped ([`FaultConfig::drop_request`]).
    host_partial: Vec<u8>,
    plant: Plant,
    wiring: Wiring,
    bridge: Bridge,
    tx: TxQueue,
    ticks: u64,
    sample_time_us: u32,
    options: MockOptions,
    /// The host's frames, decoded a second time to find the sync points.
    host_frames: Decoder,
    /// The plant's true state per tick, when asked for.
    truth: Option<TruthLog>,
}

/// The device parameters the mock's firmware gets: the board's, with the sample
/// time and encoder figure of the robot file ([`Params::encoder_counts_per_rev`]) and a
/// device id marking it as a mock.
pub fn mock_device_params(params: &Params, mock: &MockParams) -> Result<DeviceParams, MockError> {
    let mut dp = DeviceParams::mkr1000_default();
    let ts_us = (params.bench.sample_time_s * 1e6).round();
    if !(1.0..=1e6).contains(&ts_us) {
        return Err(MockError::Params(format!(
            "sample time {} s is not a whole number of microseconds between 1 us and 1 s",
            params.bench.sample_time_s
        )));
    }
    dp.sample_time_us = ts_us as u32;
    dp.default_config.sample_time_us = dp.sample_time_us;
    dp.counts_per_rev = params.encoder_counts_per_rev();
    dp.limits.supply_voltage_v = params.bench.supply_voltage_v as f32;
    dp.limits.supply_current_a = params.bench.supply_current_limit_a as f32;
    let mut id = [0u8; 16];
    id[..4].copy_from_slice(b"MOCK");
    id[8..].copy_from_slice(&mock.seed.to_be_bytes());
    dp.device_id = id;
    Ok(dp)
}

impl MockDevice {
    /// A mock at rest from the robot file's parameters and its `[mock]` table.
    pub fn new(params: &Params, options: MockOptions) -> Result<Self, MockError> {
        let mock = params.mock_params();
        mock.validate().map_err(PlantError::from)?;
        let dp = mock_device_params(params, &mock)?;
        let sample_time_us = dp.sample_time_us;
        let reset_at_tick = options
            .faults
            .reset_at_ms
            .map(|ms| ms.saturating_mul(1000) / sample_time_us as u64);
        if let Some(name) = options.faults.drop_request {
            FaultConfig::request_name(name)?;
        }
        // A motor that differs from its robot file.
        let mut motor = params.motor;
        motor.emf_constant_v_s_rad *= mock.emf_constant_factor;
        motor.resistance_ohm *= mock.resistance_factor;
        let plant = Plant::new(motor, params.bench, mock, sample_time_us as f64 * 1e-6)?;
        let capacity = if options.realtime {
            options
                .tx_buffer
                .unwrap_or(BOARD_TX_BUFFER)
                .max(MAX_FRAME_LEN)
        } else {
            FLUSH_BYTES + 64 * MAX_FRAME_LEN
        };
        Ok(Self {
            firmware: Firmware::new(dp.clone()),
            device_params: dp,
            reset_at_tick,
            host_partial: Vec::new(),
            plant,
            wiring: Wiring {
                encoder_swapped: mock.encoder_swapped,
                motor_leads_swapped: mock.motor_leads_swapped,
                current_sensor_reversed: mock.current_sensor_reversed,
            },
            bridge: Bridge {
                volts: 0.0,
                enabled: false,
            },
            tx: TxQueue {
                buf: Vec::with_capacity(capacity),
                capacity,
                faults: FaultInjector::new(options.faults)?,
                pending: None,
                advertise: options.advertise,
                disconnected: false,
                armed: false,
                urgent: false,
                checkpoint: false,
                last_seq: 0,
                trigger_seq: None,
                sync_requests: Vec::new(),
                sync_seq: None,
            },
            ticks: 0,
            sample_time_us,
            options,
            host_frames: Decoder::new(),
            truth: None,
        })
    }

    /// Feeds host bytes to the firmware; true if they held a frame other than a
    /// Heartbeat (what ends a sync point).
    pub fn receive(&mut self, bytes: &[u8]) -> bool {
        self.tx.armed = true;
        let (mut answer, mut request) = (false, false);
        let sync_seq = self.tx.sync_seq;
        self.host_frames
            .feed_all::<HostMessage>(bytes, |f| match f {
                Ok(Decoded {
                    message: HostMessage::Heartbeat,
                    ..
                }) => {}
                Ok(Decoded {
                    message: HostMessage::Ping { nonce },
                    ..
                }) => {
                    if sync::ping_ends_sync_point(nonce, sync_seq) {
                        answer = true;
                    }
                }
                Ok(Decoded { seq, .. }) => {
                    answer = true;
                    request = true;
                    if self.tx.sync_requests.len() >= SYNC_REQUESTS_MAX {
                        // Requests never answered (lost on the way): forget the oldest.
                        self.tx.sync_requests.remove(0);
                    }
                    self.tx.sync_requests.push(seq);
                }
                Err(_) => {
                    answer = true;
                    request = true;
                }
            });
        if request {
            self.tx.urgent = true;
        }
        match self.options.faults.drop_request {
            None => self.firmware.receive(bytes, &mut self.tx),
            Some(name) => self.receive_dropping(bytes, name),
        }
        answer
    }

    /// Hands the host's frames to the firmware except those of the request `name`,
    /// which are lost (counted); bytes after the last delimiter wait for the rest.
    fn receive_dropping(&mut self, bytes: &[u8], name: &str) {
        self.host_partial.extend_from_slice(bytes);
        let Some(last) = self.host_partial.iter().rposition(|&b| b == 0) else {
            return;
        };
        let rest = self.host_partial.split_off(last + 1);
        let whole = std::mem::replace(&mut self.host_partial, rest);
        for piece in whole.split_inclusive(|&b| b == 0) {
            let lost = matches!(
                Decoder::new().feed::<HostMessage>(piece),
                FeedResult::Frame { frame, .. } if frame.message.name() == name
            );
            if lost {
                self.tx.faults.count_request_dropped();
            } else {
                self.firmware.receive(piece, &mut self.tx);
            }
        }
    }

    /// The board reboots: a fresh firmware (sequence numbers and clock from 0, no
    /// handshake, the default configuration), the bridge off so the motor coasts.
    /// Bytes already handed to the link still go out.
    pub fn reset(&mut self) {
        self.firmware = Firmware::new(self.device_params.clone());
        self.bridge.enabled = false;
        self.bridge.volts = 0.0;
        self.plant.set_enabled(false);
        self.plant.set_voltage(0.0);
        self.tx.checkpoint = false;
        self.tx.faults.count_reset();
    }

    /// One control period: sample sensors, run the firmware, drive the plant.
    pub fn tick(&mut self) {
        if self.reset_at_tick == Some(self.ticks) {
            self.reset_at_tick = None;
            self.reset();
        }
        if let Some(log) = &self.truth {
            if let Ok(mut log) = log.lock() {
                log.push(TruthSample {
                    time_us: self.firmware.time_us(),
                    speed_rad_s: self.plant.speed_rad_s(),
                    current_a: self.plant.current_a(),
                });
            }
        }
        let decimation = self.firmware.config().telemetry_decimation;
        if sync::is_checkpoint_tick(self.firmware.ticks(), decimation) {
            self.tx.checkpoint = true;
        }
        // The wiring between the plant and the firmware, as the `[mock]` table says.
        let Wiring {
            encoder_swapped: swapped,
            motor_leads_swapped: leads,
            current_sensor_reversed: reversed,
        } = self.wiring;
        let count = self.plant.encoder_count();
        let mut enc = EncoderReading(if swapped { count.wrapping_neg() } else { count });
        let sensed = self.plant.sense_current_a() as f32;
        let mut cur = CurrentReading(if reversed { -sensed } else { sensed });
        self.firmware
            .tick(&mut self.bridge, &mut enc, &mut cur, &mut self.tx);
        self.plant.set_enabled(self.bridge.enabled);
        let volts = self.bridge.volts as f64;
        self.plant.set_voltage(if leads { -volts } else { volts });
        self.plant.step();
        self.ticks += 1;
    }

    /// Bytes the device has sent and not yet been taken.
    pub fn output(&mut self) -> &mut Vec<u8> {
        &mut self.tx.buf
    }

    /// The firmware's phase.
    pub fn phase(&self) -> Phase {
        self.firmware.phase()
    }

    /// Device time, µs.
    pub fn time_us(&self) -> u64 {
        self.firmware.time_us()
    }

    /// Logs the plant's true state into `log` at every tick from now on (for tests that
    /// compare what a recording shows with what the plant did).
    pub fn log_truth(&mut self, log: TruthLog) {
        self.truth = Some(log);
    }

    /// The simulated plant (true speed and current, for checks).
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    fn summary(&self, exit: MockExit) -> MockSummary {
        MockSummary {
            exit,
            ticks: self.ticks,
            time_us: self.firmware.time_us(),
            link: *self.firmware.counters(),
            faults: self.tx.faults.counts(),
        }
    }

    /// Serves the device over `stream` until the host closes it, the injected
    /// disconnect fires or `shutdown` is cancelled.
    pub async fn serve<S: AsyncRead + AsyncWrite + Unpin + Send + 'static>(
        mut self,
        stream: S,
        shutdown: CancellationToken,
    ) -> MockSummary {
        let (mut rd, mut wr) = tokio::io::split(stream);
        let (in_tx, mut in_rx) = mpsc::unbounded_channel::<Vec<u8>>();
        let reader = tokio::spawn(async move {
            let mut buf = vec![0u8; 4096];
            loop {
                match rd.read(&mut buf).await {
                    Ok(0) | Err(_) => return,
                    Ok(n) => {
                        if in_tx.send(buf[..n].to_vec()).is_err() {
                            return;
                        }
                    }
                }
            }
        });
        let (out_tx, mut out_rx) =
            mpsc::channel::<Vec<u8>>(if self.options.realtime { 1 } else { 2 });
        let writer = tokio::spawn(async move {
            while let Some(chunk) = out_rx.recv().await {
                if wr.write_all(&chunk).await.is_err() || wr.flush().await.is_err() {
                    return;
                }
            }
            let _ = wr.shutdown().await;
        });
        let exit = if self.options.realtime {
            self.run_realtime(&mut in_rx, &out_tx, &shutdown).await
        } else {
            self.run_flat_out(&mut in_rx, &out_tx, &shutdown).await
        };
        reader.abort();
        drop(out_tx);
        // What the device sent before the end goes out, unless the host stopped
        // reading (then the link is dead anyway).
        let abort = writer.abort_handle();
        if tokio::time::timeout(Duration::from_secs(1), writer)
            .await
            .is_err()
        {
            abort.abort();
        }
        self.summary(exit)
    }

    /// The clock starts to wait for the host (flat out); at a sync point (`sync`) a
    /// Ping ends the wait once its nonce shows the host read the frame that made it.
    fn begin_wait(&mut self, sync: bool) {
        let seen = self.tx.trigger_seq.take().unwrap_or(self.tx.last_seq);
        self.tx.sync_seq = sync.then_some(seen);
    }

    /// Takes the pending output as one chunk.
    fn take_chunk(&mut self) -> Vec<u8> {
        std::mem::replace(&mut self.tx.buf, Vec::with_capacity(self.tx.capacity))
    }

    /// Acts on a fault decided while sending; `Some` ends the connection.
    async fn handle_fate(&mut self, out: &mpsc::Sender<Vec<u8>>) -> Result<(), MockExit> {
        let Some(fate) = self.tx.pending.take() else {
            return Ok(());
        };
        let chunk = self.take_chunk();
        match fate {
            FrameFate::Disconnect => {
                if !chunk.is_empty() {
                    let _ = out.send(chunk).await;
                }
                Err(MockExit::Disconnected)
            }
            FrameFate::Delay(ms) | FrameFate::StallAfter(ms) => {
                // Everything before the fault goes out; the rest waits with the device.
                let (before, after) = split_last_frame(chunk);
                if !before.is_empty() && out.send(before).await.is_err() {
                    return Err(MockExit::HostClosed);
                }
                tokio::time::sleep(Duration::from_millis(ms)).await;
                if !after.is_empty() && out.send(after).await.is_err() {
                    return Err(MockExit::HostClosed);
                }
                Ok(())
            }
            FrameFate::Send => Ok(()),
        }
    }

    /// Flat out, at a sync point: hands what the firmware queued to the link without
    /// running the clock.
    async fn flush_while_waiting(&mut self, out: &mpsc::Sender<Vec<u8>>) -> Result<(), MockExit> {
        self.handle_fate(out).await?;
        if !self.tx.buf.is_empty() && out.send(self.take_chunk()).await.is_err() {
            return Err(MockExit::HostClosed);
        }
        Ok(())
    }

    async fn run_flat_out(
        &mut self,
        input: &mut mpsc::UnboundedReceiver<Vec<u8>>,
        out: &mpsc::Sender<Vec<u8>>,
        shutdown: &CancellationToken,
    ) -> MockExit {
        let lead_ticks = (self.options.max_lead_us / self.sample_time_us as u64).max(1);
        let mut last_rx_tick = 0u64;
        // The clock starts with the host's first bytes, so a run does not depend on
        // how long the host took to connect.
        tokio::select! {
            biased;
            _ = shutdown.cancelled() => return MockExit::Shutdown,
            bytes = input.recv() => match bytes {
                Some(bytes) => {
                    self.receive(&bytes);
                }
                None => return MockExit::HostClosed,
            },
        }
        loop {
            // Host bytes first, so commands act at the earliest tick.
            let mut replied = false;
            loop {
                match input.try_recv() {
                    Ok(bytes) => {
                        self.receive(&bytes);
                        last_rx_tick = self.ticks;
                        replied = !self.tx.buf.is_empty();
                    }
                    Err(mpsc::error::TryRecvError::Empty) => break,
                    Err(mpsc::error::TryRecvError::Disconnected) => return MockExit::HostClosed,
                }
            }
            if shutdown.is_cancelled() {
                return MockExit::Shutdown;
            }
            if let Err(exit) = self.handle_fate(out).await {
                return exit;
            }
            let sync = std::mem::take(&mut self.tx.urgent);
            let waiting = sync || self.ticks - last_rx_tick >= lead_ticks;
            if (replied || waiting || self.tx.buf.len() >= FLUSH_BYTES) && !self.tx.buf.is_empty() {
                let chunk = self.take_chunk();
                if out.send(chunk).await.is_err() {
                    return MockExit::HostClosed;
                }
            }
            if waiting {
                // The clock waits for the host: any bytes end a lead wait, only an
                // answer (a frame other than a Heartbeat) ends a sync point.
                // A sync point gives up after SYNC_TIMEOUT of wall time: the event it
                // waits to be answered may have been lost on a faulty link.
                let give_up = tokio::time::Instant::now() + SYNC_TIMEOUT;
                self.begin_wait(sync);
                loop {
                    tokio::select! {
                        biased;
                        _ = shutdown.cancelled() => return MockExit::Shutdown,
                        _ = tokio::time::sleep_until(give_up), if sync => break,
                        bytes = input.recv() => match bytes {
                            Some(bytes) => {
                                let answer = self.receive(&bytes);
                                last_rx_tick = self.ticks;
                                if answer || !sync {
                                    break;
                                }
                                // A Heartbeat's Ack or a Pong goes out while the clock
                                // still waits: the host may need that Pong to learn
                                // that the reply it waits for was lost.
                                if let Err(exit) = self.flush_while_waiting(out).await {
                                    return exit;
                                }
                            }
                            None => return MockExit::HostClosed,
                        },
                    }
                }
                self.tx.sync_seq = None;
                continue;
            }
            let batch = TICKS_PER_BATCH.min((lead_ticks - (self.ticks - last_rx_tick)) as u32);
            for _ in 0..batch {
                self.tick();
                if self.tx.pending.is_some() || self.tx.urgent || self.tx.buf.len() >= FLUSH_BYTES {
                    break;
                }
            }
            tokio::task::yield_now().await;
        }
    }

    async fn run_realtime(
        &mut self,
        input: &mut mpsc::UnboundedReceiver<Vec<u8>>,
        out: &mpsc::Sender<Vec<u8>>,
        shutdown: &CancellationToken,
    ) -> MockExit {
        let period = Duration::from_micros(self.sample_time_us as u64);
        let start = tokio::time::Instant::now();
        let mut interval = tokio::time::interval(Duration::from_millis(1));
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        loop {
            tokio::select! {
                biased;
                _ = shutdown.cancelled() => return MockExit::Shutdown,
                bytes = input.recv() => match bytes {
                    Some(bytes) => {
                        self.receive(&bytes);
                    }
                    None => return MockExit::HostClosed,
                },
                _ = interval.tick() => {
                    let due = (start.elapsed().as_nanos() / period.as_nanos()) as u64;
                    while self.ticks < due {
                        self.tick();
                        self.drain_nonblocking(out);
                        // Ticks caught up after this process was not scheduled: the
                        // board's USB would have moved its bytes meanwhile, so the
                        // link's writer gets to run before the buffer fills (it still
                        // fills, and drops, when the host does not read).
                        if self.tx.buf.len() * 2 >= self.tx.capacity && out.capacity() == 0 {
                            tokio::task::yield_now().await;
                            self.drain_nonblocking(out);
                        }
                    }
                }
            }
            if let Err(exit) = self.handle_fate(out).await {
                return exit;
            }
            self.drain_nonblocking(out);
            if out.is_closed() {
                return MockExit::HostClosed;
            }
        }
    }

    /// Real time: moves queued bytes to the link if it has room, never waiting; what
    /// does not fit stays queued and the firmware sees a fuller buffer.
    fn drain_nonblocking(&mut self, out: &mpsc::Sender<Vec<u8>>) {
        if self.tx.buf.is_empty() || self.tx.pending.is_some() {
            return;
        }
        if let Ok(permit) = out.try_reserve() {
            let chunk = self.take_chunk();
            permit.send(chunk);
        }
    }
}

/// Most host requests whose replies the mock watches for at once (flat out every
/// reply is sent within the receive that decoded its request).
const SYNC_REQUESTS_MAX: usize = 64;

/// The request sequence number a reply carries, if the message is a reply.
fn reply_seq(m: &DeviceMessage) -> Option<u32> {
    match m {
        DeviceMessage::HelloAck(h) => Some(h.seq),
        DeviceMessage::Pong { seq, .. }
        | DeviceMessage::Ack { seq }
        | DeviceMessage::Nack { seq, .. } => Some(*seq),
        DeviceMessage::Status(s) => Some(s.seq),
        DeviceMessage::Telemetry(_) | DeviceMessage::Event(_) => None,
    }
}

/// Variant index of [`DeviceMessage::Event`] on the wire (postcard's enum tag).
const EVENT_TAG: u8 = 5;
/// Variant index of [`DeviceMessage::Telemetry`] on the wire.
const TELEMETRY_TAG: u8 = 4;

/// The sequence number and the enum tag of the message in a wire frame, read from
/// the first COBS block(s) without decoding the frame: version byte, varint
/// sequence number, varint tag.
fn frame_head(frame: &[u8]) -> Option<(u32, u8)> {
    let mut raw = [0u8; 12];
    let (mut n, mut i) = (0, 0);
    while i < frame.len() && n < raw.len() {
        let code = frame[i] as usize;
        if code == 0 {
            break;
        }
        i += 1;
        for _ in 1..code {
            if i >= frame.len() || n >= raw.len() {
                break;
            }
            raw[n] = frame[i];
            n += 1;
            i += 1;
        }
        if code < 0xFF && n < raw.len() {
            raw[n] = 0;
            n += 1;
        }
    }
    // Sequence number: a LEB128 varint of at most five bytes after the version.
    let mut seq: u32 = 0;
    let mut j = 1;
    loop {
        let b = *raw[..n].get(j)?;
        seq |= ((b & 0x7f) as u32).checked_shl(7 * (j as u32 - 1))?;
        j += 1;
        if b & 0x80 == 0 {
            break;
        }
        if j > 5 {
            return None;
        }
    }
    raw[..n].get(j).map(|&tag| (seq, tag))
}

/// Splits a chunk before its last frame (the one a fault applies to).
fn split_last_frame(mut chunk: Vec<u8>) -> (Vec<u8>, Vec<u8>) {
    let end = chunk.len().saturating_sub(1);
    let cut = chunk[..end]
        .iter()
        .rposition(|&b| b == 0)
        .map(|p| p + 1)
        .unwrap_or(0);
    let after = chunk.split_off(cut);
    (chunk, after)
}

#[cfg(test)]
mod tests {
    use super::*;
    use hopbench_protocol::{EventKind, Sample, TelemetryBatch};

    #[test]
    fn frame_head_reads_seq_and_variant_without_decoding() {
        let ev = DeviceMessage::Event(hopbench_protocol::Event {
            time_us: 1,
            index: 2,
            kind: EventKind::WatchdogExpired,
        });
        let mut batch = TelemetryBatch::default();
        batch.samples.push(Sample::default()).unwrap();
        for (seq, msg, tag) in [
            (3u32, ev.clone(), EVENT_TAG),
            (300_000, ev, EVENT_TAG),
            (0, DeviceMessage::Ack { seq: 0 }, 2),
            (129, DeviceMessage::Telemetry(batch), TELEMETRY_TAG),
        ] {
            let f = hopbench_protocol::frame::encode_frame_vec(seq, &msg).unwrap();
            assert_eq!(frame_head(&f), Some((seq, tag)), "{msg:?} seq {seq}");
        }
    }

    fn frames_of(bytes: &[u8]) -> Vec<(u32, DeviceMessage)> {
        let mut out = Vec::new();
        Decoder::new().feed_all::<DeviceMessage>(bytes, |f| {
            if let Ok(f) = f {
                out.push((f.seq, f.message));
            }
        });
        out
    }

    fn pings(from: u32, n: u32) -> Vec<u8> {
        let mut burst = Vec::new();
        for k in 0..n {
            let ping = HostMessage::Ping { nonce: k };
            burst.extend(hopbench_protocol::frame::encode_frame_vec(from + k, &ping).unwrap());
        }
        burst
    }

    /// The answer to each request `from..from + n`, by the request's seq.
    fn answers(got: &[(u32, DeviceMessage)], from: u32, n: u32) -> Vec<Vec<DeviceMessage>> {
        (from..from + n)
            .map(|seq| {
                got.iter()
                    .map(|(_, m)| m.clone())
                    .filter(|m| match m {
                        DeviceMessage::Pong { seq: s, .. } | DeviceMessage::Nack { seq: s, .. } => {
                            *s == seq
                        }
                        _ => false,
                    })
                    .collect()
            })
            .collect()
    }

    /// Many requests in one read: flat out every one is answered; on the board's
    /// transmit buffer the ones beyond the bound are refused with `Nack(Busy)`, and
    /// each request gets exactly one answer.
    #[test]
    fn requests_in_flight_are_each_answered_once() {
        use hopbench_firmware::link::REPLIES_WAITING_MAX;
        let params = Params::default_paper();
        let n = 3 * REPLIES_WAITING_MAX as u32;
        let mut m = MockDevice::new(&params, MockOptions::default()).unwrap();
        m.receive(&pings(10, n));
        let got = frames_of(&std::mem::take(m.output()));
        let a = answers(&got, 10, n);
        assert!(
            a.iter().enumerate().all(|(k, a)| a.as_slice()
                == [DeviceMessage::Pong {
                    seq: 10 + k as u32,
                    nonce: k as u32
                }]),
            "{a:?}"
        );

        // Real time on a transmit buffer of one frame: it holds one Pong, so the
        // rest waits or is refused.
        let mut m = MockDevice::new(
            &params,
            MockOptions {
                realtime: true,
                tx_buffer: Some(1),
                ..MockOptions::default()
            },
        )
        .unwrap();
        m.receive(&pings(10, n));
        let refused = m.firmware.requests_refused() as usize;
        assert!(refused > 0, "the buffer of one frame held them all");
        let mut got = Vec::new();
        for _ in 0..4 * n {
            got.extend(frames_of(&std::mem::take(m.output())));
            m.tick();
        }
        let a = answers(&got, 10, n);
        // The first requests are carried out (those the buffer held, then the
        // waiting bound's worth), the rest refused; one answer each.
        let pongs = n as usize - refused;
        assert!(pongs > REPLIES_WAITING_MAX, "{pongs}");
        for (k, a) in a.iter().enumerate() {
            let seq = 10 + k as u32;
            let want = if k < pongs {
                DeviceMessage::Pong {
                    seq,
                    nonce: k as u32,
                }
            } else {
                DeviceMessage::Nack {
                    seq,
                    reason: hopbench_protocol::NackReason::Busy,
                }
            };
            assert_eq!(a.as_slice(), [want], "request {k}");
        }
    }

    /// A checkpoint's telemetry frame makes a sync point; a Heartbeat's Ack queued
    /// after it does not move it: a Ping whose nonce is the checkpoint frame's seq ends
    /// the wait (it once had to show the Ack as well, and the wait ran out instead).
    #[test]
    fn a_ping_ends_a_checkpoint_wait_whatever_was_queued_after_the_checkpoint() {
        let params = Params::default_paper();
        let mut m = MockDevice::new(&params, MockOptions::default()).unwrap();
        let hb =
            |seq| hopbench_protocol::frame::encode_frame_vec(seq, &HostMessage::Heartbeat).unwrap();
        m.receive(&hb(1));
        m.output().clear();
        let mut checkpoint = None;
        while checkpoint.is_none() {
            m.tick();
            if std::mem::take(&mut m.tx.urgent) {
                let got = frames_of(&std::mem::take(m.output()));
                checkpoint = got
                    .iter()
                    .rev()
                    .find(|(_, msg)| matches!(msg, DeviceMessage::Telemetry(_)))
                    .map(|f| f.0);
            }
        }
        let checkpoint = checkpoint.unwrap();
        // The host's Heartbeat arrives before the device waits: its Ack follows.
        m.receive(&hb(2));
        assert!(m.tx.last_seq > checkpoint, "the Ack came after");
        m.begin_wait(true);
        let early = HostMessage::Ping {
            nonce: checkpoint - 1,
        };
        let early = hopbench_protocol::frame::encode_frame_vec(3, &early).unwrap();
        assert!(
            !m.receive(&early),
            "a Ping that has not seen the checkpoint"
        );
        let ping = HostMessage::Ping { nonce: checkpoint };
        let ping = hopbench_protocol::frame::encode_frame_vec(4, &ping).unwrap();
        assert!(
            m.receive(&ping),
            "the Ping that read the checkpoint ends the wait"
        );
    }

    /// An injected reset boots the firmware again: its frames number from 0, it is
    /// not configured, and the motor coasts (the bridge is off, the wheel still turns).
    #[test]
    fn a_reset_restarts_the_firmware_and_the_motor_coasts() {
        let params = Params::default_paper();
        let mut m = MockDevice::new(
            &params,
            MockOptions {
                faults: FaultConfig {
                    reset_at_ms: Some(400),
                    ..FaultConfig::default()
                },
                ..MockOptions::default()
            },
        )
        .unwrap();
        let config = m.firmware.params().default_config;
        let spin = HostMessage::SpinUp(hopbench_protocol::SpinUp {
            target_rad_s: 100.0,
            ramp_rad_s2: 1000.0,
            settle_tolerance_rad_s: 5.0,
            hold_ms: 10,
        });
        for (seq, msg) in [(1, HostMessage::Configure(config)), (2, spin)] {
            m.receive(&hopbench_protocol::frame::encode_frame_vec(seq, &msg).unwrap());
        }
        for _ in 0..800 {
            m.tick();
            if m.ticks % 100 == 0 {
                let hb = HostMessage::Heartbeat;
                let f = hopbench_protocol::frame::encode_frame_vec(3, &hb).unwrap();
                m.receive(&f);
            }
        }
        m.output().clear();
        assert_eq!(m.phase(), Phase::Hold);
        assert!(m.firmware.configured());
        let speed = m.plant().speed_rad_s();
        m.tick();
        assert_eq!(m.summary(MockExit::Shutdown).faults.resets, 1);
        assert_eq!(m.phase(), Phase::Idle);
        assert!(!m.firmware.configured());
        assert_eq!(m.time_us(), m.sample_time_us as u64, "the clock restarted");
        for _ in 0..40 {
            m.tick();
        }
        let got = frames_of(&std::mem::take(m.output()));
        assert_eq!(got.first().map(|f| f.0), Some(0), "{got:?}");
        let coasting = m.plant().speed_rad_s();
        assert!(
            coasting > 0.5 * speed && coasting < speed,
            "{speed} -> {coasting}"
        );
    }

    /// `drop_request` loses every frame of the named request, split anywhere, and
    /// passes the others.
    #[test]
    fn a_dropped_request_never_reaches_the_firmware() {
        let params = Params::default_paper();
        let mut m = MockDevice::new(
            &params,
            MockOptions {
                faults: FaultConfig {
                    drop_request: Some("get_status"),
                    ..FaultConfig::default()
                },
                ..MockOptions::default()
            },
        )
        .unwrap();
        let mut bytes = Vec::new();
        for (seq, msg) in [
            (1, HostMessage::Ping { nonce: 5 }),
            (2, HostMessage::GetStatus),
            (3, HostMessage::Ping { nonce: 6 }),
        ] {
            bytes.extend(hopbench_protocol::frame::encode_frame_vec(seq, &msg).unwrap());
        }
        for chunk in bytes.chunks(3) {
            m.receive(chunk);
        }
        let got = frames_of(&std::mem::take(m.output()));
        let replies: Vec<DeviceMessage> = got.into_iter().map(|f| f.1).collect();
        assert_eq!(
            replies,
            [
                DeviceMessage::Pong { seq: 1, nonce: 5 },
                DeviceMessage::Pong { seq: 3, nonce: 6 }
            ]
        );
        assert_eq!(m.summary(MockExit::Shutdown).faults.requests_dropped, 1);
        assert_eq!(m.firmware.counters().frames_received, 2);
        let e = MockDevice::new(
            &params,
            MockOptions {
                faults: FaultConfig {
                    drop_request: Some("nope"),
                    ..FaultConfig::default()
                },
                ..MockOptions::default()
            },
        )
        .err()
        .expect("an unknown request is refused");
        assert!(
            e.to_string().contains("no host request is named \"nope\""),
            "{e}"
        );
    }

    /// At a sync point the clock waits, but what a Ping asks for goes out at once: a
    /// host whose reply was lost learns from that Pong that the reply is not coming.
    /// (The Pong once waited with the clock, until the sync point gave up after
    /// [`SYNC_TIMEOUT`] of wall time.)
    #[tokio::test(start_paused = true)]
    async fn a_ping_that_does_not_end_a_sync_point_is_answered_during_the_wait() {
        let params = Params::default_paper();
        let m = MockDevice::new(&params, MockOptions::default()).unwrap();
        let (host, dev) = tokio::io::duplex(crate::IN_PROCESS_PIPE);
        let (mut rd, mut host) = tokio::io::split(host);
        let shutdown = CancellationToken::new();
        let served = tokio::spawn(m.serve(dev, shutdown.clone()));
        let mut decoder = Decoder::new();
        let mut read_until = async |want: fn(&DeviceMessage) -> bool| {
            let mut buf = vec![0u8; 4096];
            loop {
                let n = rd.read(&mut buf).await.unwrap();
                let mut got = None;
                decoder.feed_all::<DeviceMessage>(&buf[..n], |f| {
                    if let Ok(f) = f {
                        if got.is_none() && want(&f.message) {
                            got = Some((f.seq, f.message));
                        }
                    }
                });
                if let Some(g) = got {
                    return g;
                }
            }
        };
        let frame =
            |seq, msg: &HostMessage| hopbench_protocol::frame::encode_frame_vec(seq, msg).unwrap();
        // The Status makes a sync point; the host "lost" it and pings with the
        // nonce of the frame before it, which does not end the wait.
        let hello = HostMessage::Hello {
            protocol_version: u16::from(hopbench_protocol::PROTOCOL_VERSION),
        };
        host.write_all(&frame(1, &hello)).await.unwrap();
        let (ack_seq, _) = read_until(|m| matches!(m, DeviceMessage::HelloAck(_))).await;
        host.write_all(&frame(2, &HostMessage::GetStatus))
            .await
            .unwrap();
        let (status_seq, _) = read_until(|m| matches!(m, DeviceMessage::Status(_))).await;
        assert!(status_seq > ack_seq);
        let start = tokio::time::Instant::now();
        let ping = HostMessage::Ping { nonce: ack_seq };
        host.write_all(&frame(3, &ping)).await.unwrap();
        let (pong_seq, pong) = read_until(|m| matches!(m, DeviceMessage::Pong { .. })).await;
        assert_eq!(
            pong,
            DeviceMessage::Pong {
                seq: 3,
                nonce: ack_seq
            }
        );
        assert_eq!(pong_seq, status_seq + 1, "nothing ran in between");
        assert_eq!(start.elapsed(), Duration::ZERO, "answered during the wait");
        shutdown.cancel();
        let summary = served.await.unwrap();
        assert_eq!(summary.ticks, 0, "the clock never ran");
    }

    /// Real time, ticks caught up at once after the process went unscheduled (the
    /// clock jumps 100 ms at a time: 200 ticks, about 5 KB of telemetry, five times
    /// the board's buffer) reach a host that reads, as the board's USB moves bytes
    /// while it ticks; a host that does not read still loses telemetry to the full
    /// buffer.
    #[tokio::test(start_paused = true)]
    async fn ticks_caught_up_after_a_stall_reach_a_host_that_reads() {
        async fn stalled(read: bool) -> MockSummary {
            let params = Params::default_paper();
            let options = MockOptions {
                realtime: true,
                ..MockOptions::default()
            };
            let m = MockDevice::new(&params, options).unwrap();
            let pipe = if read { crate::IN_PROCESS_PIPE } else { 4096 };
            let (mut host, dev) = tokio::io::duplex(pipe);
            let shutdown = CancellationToken::new();
            let served = tokio::spawn(m.serve(dev, shutdown.clone()));
            let reader = tokio::spawn(async move {
                let mut buf = vec![0u8; 1 << 16];
                if read {
                    while let Ok(1..) = host.read(&mut buf).await {}
                }
                // A host that does not read keeps the link open.
                std::future::pending::<()>().await;
            });
            // The mock's clock starts.
            tokio::time::sleep(Duration::from_millis(1)).await;
            for _ in 0..10 {
                tokio::time::advance(Duration::from_millis(100)).await;
                // Everything runs until only timers are left.
                tokio::time::sleep(Duration::from_millis(1)).await;
            }
            shutdown.cancel();
            let summary = served.await.unwrap();
            reader.abort();
            summary
        }
        let read = stalled(true).await;
        assert!(read.ticks >= 2000, "{} ticks", read.ticks);
        assert_eq!(read.link.telemetry_dropped, 0, "{read:?}");
        let unread = stalled(false).await;
        assert!(unread.ticks >= 2000, "{} ticks", unread.ticks);
        assert!(unread.link.telemetry_dropped > 1000, "{unread:?}");
    }

    #[test]
    fn split_keeps_whole_frames_before_the_last() {
        let (a, b) = split_last_frame(b"ab\0cd\0ef\0".to_vec());
        assert_eq!(
            (a.as_slice(), b.as_slice()),
            (&b"ab\0cd\0"[..], &b"ef\0"[..])
        );
        let (a, b) = split_last_frame(b"ef\0".to_vec());
        assert_eq!((a.as_slice(), b.as_slice()), (&b""[..], &b"ef\0"[..]));
    }

    /// Mean measured speed and current over the last 50 samples of a 2.5 V open-loop
    /// pulse of 300 ms (or of what ran of it before a trip), on a mock with the `[mock]` table `mock`.
    fn pulse_response(mock: MockParams) -> (f32, f32) {
        use hopbench_protocol::frame::encode_frame_vec;
        let mut params = Params::default_paper();
        params.mock = Some(mock);
        let mut dev = MockDevice::new(&params, MockOptions::default()).unwrap();
        let config = dev.firmware.params().default_config;
        let mut frames = encode_frame_vec(1, &HostMessage::Configure(config)).unwrap();
        let pulse = hopbench_protocol::OpenLoop {
            voltage_v: 2.5,
            duration_ms: 300,
        };
        frames.extend(encode_frame_vec(2, &HostMessage::OpenLoop(pulse)).unwrap());
        dev.receive(&frames);
        for _ in 0..600 {
            dev.tick();
        }
        let mut decoder = Decoder::new();
        let mut samples = Vec::new();
        decoder.feed_all::<DeviceMessage>(dev.output(), |f| {
            if let Ok(Decoded {
                message: DeviceMessage::Telemetry(b),
                ..
            }) = f
            {
                samples.extend(
                    b.samples
                        .iter()
                        .filter(|s| s.phase == Phase::OpenLoop)
                        .copied(),
                );
            }
        });
        assert!(
            samples.len() >= 100,
            "{} samples of the pulse",
            samples.len()
        );
        let tail = &samples[samples.len() - 50..];
        let mean = |f: fn(&Sample) -> f32| tail.iter().map(f).sum::<f32>() / tail.len() as f32;
        (mean(|s| s.speed_rad_s), mean(|s| s.current_a))
    }

    #[test]
    fn each_wiring_fault_changes_the_signs_the_firmware_sees_as_documented() {
        let d = MockParams::default();
        let (w, i) = pulse_response(d);
        assert!(w > 10.0 && i > 0.05, "healthy: {w} rad/s, {i} A");
        for (mock, want_w, want_i) in [
            (
                MockParams {
                    encoder_swapped: true,
                    ..d
                },
                -1.0,
                1.0,
            ),
            (
                MockParams {
                    motor_leads_swapped: true,
                    ..d
                },
                -1.0,
                -1.0,
            ),
            (
                MockParams {
                    current_sensor_reversed: true,
                    ..d
                },
                1.0,
                -1.0,
            ),
        ] {
            let (w2, i2) = pulse_response(mock);
            // Before the reverse-motion trip ends a backwards pulse, the magnitudes
            // are the healthy ones within the noise.
            assert_eq!(
                (w2.signum(), i2.signum()),
                (want_w, want_i),
                "{mock:?}: {w2}, {i2}"
            );
        }
        // A motor with 1.2 times the file's K speeds up faster (the mechanical time
        // constant J R / K^2 shrinks by 1.44): 300 ms in, it turns faster.
        let (w_k, _) = pulse_response(MockParams {
            emf_constant_factor: 1.2,
            ..d
        });
        assert!(w_k > 1.05 * w, "{w_k} vs {w}");
    }
}
