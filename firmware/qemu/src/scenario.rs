//! The target scenarios, shared by the emulated Cortex-M0 run (`main.rs`) and the host
//! reference test (`firmware/tests/target_reference.rs`, which includes this file).
//!
//! Everything here is `no_std`, allocation-free and f32-only: a fixed-step motor model
//! ([`MotorF32`]), the simulated hardware the unchanged firmware library drives
//! ([`Io`], [`TxBuf`]), a host side that frames commands and decodes what the device
//! sends ([`Run`]), and the scenarios, each returning pass or fail with a reason.

use core::fmt::Write;

use heapless::Vec;
use hopbench_firmware::queues::{ByteQueue, RECEIVE_PER_TICK};
use hopbench_firmware::{CurrentSensor, DeviceParams, Encoder, Firmware, MotorDriver, Transmit};
use hopbench_protocol::{
    encode_frame, Brake, Config, Decoder, DeviceMessage, EventKind, FaultCode, FeedResult,
    HostMessage, NackReason, Phase, Sample, SpinUp, TelemetryBatch, MAX_FRAME_LEN,
    PROTOCOL_VERSION, TELEMETRY_BATCH_MAX,
};

/// Why a scenario failed.
pub type Detail = heapless::String<96>;
/// A scenario's verdict.
pub type Outcome = Result<(), Detail>;

/// Fails the scenario with the formatted detail unless the condition holds (a NaN in
/// a comparison fails it).
macro_rules! ensure {
    ($cond:expr, $($arg:tt)*) => {
        let holds: bool = $cond;
        if !holds {
            let mut detail = Detail::new();
            let _ = core::write!(detail, $($arg)*);
            return Err(detail);
        }
    };
}

/// The paper's "Estimated parameters of the motor" (as in the host test bench).
pub const J: f32 = 3.42e-5;
/// Viscous friction, N m s.
pub const B: f32 = 2.20e-5;
/// Back-EMF and torque constant, V per rad/s.
pub const KE: f32 = 47.96e-3;
/// Winding inductance, H.
pub const L: f32 = 7.75e-3;
/// Winding resistance, ohm.
pub const R: f32 = 11.36;

/// Tolerances of the experiment against the host test bench's f64 run: the plant
/// speed, rad/s; the firmware's estimated speed, rad/s (three estimator resolutions of
/// 0.77 rad/s: a count that falls on the other side of an encoder edge moves the
/// extrapolated estimate by 1.5 resolutions); the applied voltage, V.
pub const TOL_OMEGA: f32 = 0.5;
/// See [`TOL_OMEGA`].
pub const TOL_SPEED: f32 = 2.5;
/// See [`TOL_OMEGA`].
pub const TOL_VOLTS: f32 = 0.5;
/// Event ticks: commanded and ramp transitions (SpinUp, Hold, Brake) within 2 ticks.
pub const TOL_TICKS: u32 = 2;
/// Event ticks decided by a quantized speed crossing a threshold on a slow approach
/// (Settled, and Idle at the end of the short-brake tail, time constant J R / K^2 =
/// 0.17 s) within 40 ticks (20 ms).
pub const TOL_TICKS_THRESHOLD: u32 = 40;

/// A simulated motor, bridge and encoder: what the scenarios drive.
pub trait Plant {
    /// The bridge state and voltage the firmware wrote this tick.
    fn drive(&mut self, enabled: bool, volts: f32);
    /// Advances one control period with the voltage applied at its start.
    fn advance(&mut self);
    /// Encoder count (x4 quadrature, wrapping).
    fn count(&self) -> i32;
    /// Winding current, A.
    fn current_a(&self) -> f32;
    /// Flywheel speed, rad/s.
    fn omega(&self) -> f32;
    /// Forces the speed (an outside drive, for the overspeed trip).
    fn set_omega(&mut self, omega: f32);
    /// Holds the rotor at rest (stall injection).
    fn lock(&mut self, locked: bool);
}

/// The paper's DC motor for the target: the zero-order-hold discretization of
/// x = [omega, i] at the control period, one fixed step per tick, in f32 only. The
/// encoder accumulates whole counts and a fraction, so its resolution does not
/// decay as the angle grows.
#[derive(Debug, Clone)]
pub struct MotorF32 {
    phi: [[f32; 2]; 2],
    gamma: [f32; 2],
    coast: f32,
    counts_per_rad: f32,
    ts: f32,
    omega: f32,
    current: f32,
    counts: i32,
    frac: f32,
    enabled: bool,
    volts: f32,
    locked: bool,
}

impl MotorF32 {
    /// At rest, bridge off, for a period of `ts` seconds and `counts_per_rev` counts.
    pub fn new(ts: f32, counts_per_rev: u32) -> Self {
        let (phi, gamma) = zoh(ts);
        Self {
            phi,
            gamma,
            coast: libm::expf(-B / J * ts),
            counts_per_rad: counts_per_rev as f32 / (2.0 * core::f32::consts::PI),
            ts,
            omega: 0.0,
            current: 0.0,
            counts: 0,
            frac: 0.0,
            enabled: false,
            volts: 0.0,
            locked: false,
        }
    }
}

/// Zero-order-hold discretization (Phi, Gamma) of the motor for a period `ts`, by the
/// closed form of the 2x2 matrix exponential with real, distinct eigenvalues. The
/// small eigenvalue comes from the product of the two, not a difference of nearly
/// equal numbers, and Gamma from `expm1`, not from `Phi - I`.
pub fn zoh(ts: f32) -> ([[f32; 2]; 2], [f32; 2]) {
    let a = [[-B / J, KE / J], [-KE / L, -R / L]];
    let tr = a[0][0] + a[1][1];
    let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
    let disc = libm::sqrtf(tr * tr / 4.0 - det);
    let l2 = tr / 2.0 - disc;
    let l1 = det / l2;
    let (e1, e2) = (libm::expf(l1 * ts), libm::expf(l2 * ts));
    let c0 = (l1 * e2 - l2 * e1) / (l1 - l2);
    let c1 = (e1 - e2) / (l1 - l2);
    let phi = [
        [c0 + c1 * a[0][0], c1 * a[0][1]],
        [c1 * a[1][0], c0 + c1 * a[1][1]],
    ];
    // Gamma = (integral of exp(A t) over the period) B with B = [0, 1/L]; the
    // integral is d0 I + d1 A, with (exp(l ts) - 1) / l by expm1 for precision.
    let (q1, q2) = (libm::expm1f(l1 * ts) / l1, libm::expm1f(l2 * ts) / l2);
    let d0 = (l1 * q2 - l2 * q1) / (l1 - l2);
    let d1 = (q1 - q2) / (l1 - l2);
    let gamma = [d1 * a[0][1] / L, (d0 + d1 * a[1][1]) / L];
    (phi, gamma)
}

impl Plant for MotorF32 {
    fn drive(&mut self, enabled: bool, volts: f32) {
        self.enabled = enabled;
        self.volts = volts;
    }

    fn advance(&mut self) {
        let (w, i) = (self.omega, self.current);
        if self.enabled {
            let v = self.volts;
            self.omega = self.phi[0][0] * w + self.phi[0][1] * i + self.gamma[0] * v;
            self.current = self.phi[1][0] * w + self.phi[1][1] * i + self.gamma[1] * v;
        } else {
            // Bridge off: no current, the flywheel coasts against friction.
            self.current = 0.0;
            self.omega = w * self.coast;
        }
        if self.locked {
            self.omega = 0.0;
        }
        self.frac += 0.5 * (w + self.omega) * self.ts * self.counts_per_rad;
        let whole = libm::floorf(self.frac);
        self.counts = self.counts.wrapping_add(whole as i32);
        self.frac -= whole;
    }

    fn count(&self) -> i32 {
        self.counts
    }

    fn current_a(&self) -> f32 {
        self.current
    }

    fn omega(&self) -> f32 {
        self.omega
    }

    fn set_omega(&mut self, omega: f32) {
        self.omega = omega;
    }

    fn lock(&mut self, locked: bool) {
        self.locked = locked;
    }
}

/// The motor driver as the firmware sees it: what it last wrote.
#[derive(Debug, Clone, Copy, Default)]
pub struct Driver {
    /// Bridge enabled.
    pub enabled: bool,
    /// Signed voltage, V.
    pub volts: f32,
}

impl MotorDriver for Driver {
    fn set_voltage(&mut self, volts: f32) {
        self.volts = volts;
    }
    fn set_enabled(&mut self, enabled: bool) {
        self.enabled = enabled;
    }
}

/// The encoder reading of this tick.
#[derive(Debug, Clone, Copy, Default)]
pub struct Counts(pub i32);

impl Encoder for Counts {
    fn count(&mut self) -> i32 {
        self.0
    }
}

/// The current reading of this tick, A.
#[derive(Debug, Clone, Copy, Default)]
pub struct Amps(pub f32);

impl CurrentSensor for Amps {
    fn current_a(&mut self) -> f32 {
        self.0
    }
}

/// The simulated hardware of one tick.
#[derive(Debug, Clone, Copy, Default)]
pub struct Io {
    /// Motor driver.
    pub driver: Driver,
    /// Encoder.
    pub counts: Counts,
    /// Current sensor.
    pub amps: Amps,
}

/// The board's transmit queue's length, bytes (`firmware/mkr1000`'s `TX_QUEUE`),
/// emptied by the host after every tick as the USB interrupt empties the board's; one
/// tick sends at most a few hundred bytes.
pub const TX_CAPACITY: usize = 2048;

/// The board's receive queue's length, bytes (`firmware/mkr1000`'s `RX_QUEUE`).
pub const RX_CAPACITY: usize = 512;

/// The board's receive queue: the host's bytes, put in by the harness as the USB
/// interrupt puts them in, taken by the tick path.
pub type RxQueue = ByteQueue<RX_CAPACITY>;

/// The device's transmitter: the board's queue, whole frames or nothing.
pub struct TxBuf {
    queue: ByteQueue<TX_CAPACITY>,
    /// Frames refused for lack of room.
    pub refused: u32,
}

impl TxBuf {
    /// Empty.
    pub const fn new() -> Self {
        Self {
            queue: ByteQueue::new(),
            refused: 0,
        }
    }
}

impl Default for TxBuf {
    fn default() -> Self {
        Self::new()
    }
}

impl Transmit for TxBuf {
    fn free(&self) -> usize {
        self.queue.free()
    }
    fn send(&mut self, frame: &[u8]) -> bool {
        let sent = self.queue.send(frame);
        if !sent {
            self.refused += 1;
        }
        sent
    }
}

/// The whole tick path as the board's timer interrupt runs it: the received bytes
/// from the receive queue (at most [`RECEIVE_PER_TICK`]), then one control tick,
/// its frames into the transmit queue.
#[inline(never)]
pub fn tick_path(fw: &mut Firmware, rx: &mut RxQueue, io: &mut Io, tx: &mut TxBuf) {
    fw.receive_from(rx, RECEIVE_PER_TICK, tx);
    fw.tick(&mut io.driver, &mut io.counts, &mut io.amps, tx);
}

/// Runs the tick path and, on the target, measures it.
pub trait Stepper {
    /// Runs [`tick_path`] (or the target's wrapper of it) and returns its cost in
    /// instructions (0 when not measured).
    fn step(&mut self, fw: &mut Firmware, rx: &mut RxQueue, io: &mut Io, tx: &mut TxBuf) -> u32;
}

/// Runs the tick path unmeasured (the host).
pub struct Unmetered;

impl Stepper for Unmetered {
    fn step(&mut self, fw: &mut Firmware, rx: &mut RxQueue, io: &mut Io, tx: &mut TxBuf) -> u32 {
        tick_path(fw, rx, io, tx);
        0
    }
}

/// A reply as the host records it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reply {
    /// Ack.
    Ack,
    /// Nack with its reason.
    Nack(NackReason),
    /// Pong with its nonce.
    Pong(u32),
    /// HelloAck with the protocol version.
    HelloAck(u16),
    /// Status with the phase.
    Status(Phase),
}

/// What the host decoded from the device's frames.
#[derive(Debug, Clone, Default)]
pub struct DeviceLog {
    /// Events with the device tick index they carry (the first 48).
    pub events: Vec<(u32, EventKind), 48>,
    /// Events beyond the first 48.
    pub events_lost: u32,
    /// Replies with the request's sequence number (the first 40).
    pub replies: Vec<(u32, Reply), 40>,
    /// Telemetry samples received.
    pub samples: u32,
    /// Samples whose index was not the previous one plus one.
    pub sample_gaps: u32,
    /// Last sample index received.
    pub last_index: Option<u32>,
    /// Telemetry frames received, and of them those with a full batch.
    pub batches: u32,
    /// See [`DeviceLog::batches`].
    pub full_batches: u32,
    /// Device frames that did not decode (never expected).
    pub bad_frames: u32,
    /// Device sequence numbers not the previous one plus one.
    pub seq_gaps: u32,
    last_seq: Option<u32>,
}

impl DeviceLog {
    fn record(&mut self, seq: u32, message: DeviceMessage) {
        if let Some(last) = self.last_seq {
            if seq != last.wrapping_add(1) {
                self.seq_gaps += 1;
            }
        }
        self.last_seq = Some(seq);
        let reply = match message {
            DeviceMessage::Telemetry(TelemetryBatch { samples }) => {
                self.batches += 1;
                if samples.len() == TELEMETRY_BATCH_MAX {
                    self.full_batches += 1;
                }
                for s in &samples {
                    if let Some(last) = self.last_index {
                        if s.index != last.wrapping_add(1) {
                            self.sample_gaps += 1;
                        }
                    }
                    self.last_index = Some(s.index);
                    self.samples += 1;
                }
                return;
            }
            DeviceMessage::Event(e) => {
                if self.events.push((e.index, e.kind)).is_err() {
                    self.events_lost += 1;
                }
                return;
            }
            DeviceMessage::Ack { seq } => (seq, Reply::Ack),
            DeviceMessage::Nack { seq, reason } => (seq, Reply::Nack(reason)),
            DeviceMessage::Pong { seq, nonce } => (seq, Reply::Pong(nonce)),
            DeviceMessage::HelloAck(h) => (h.seq, Reply::HelloAck(h.protocol_version)),
            DeviceMessage::Status(s) => (s.seq, Reply::Status(s.phase)),
        };
        let _ = self.replies.push(reply);
    }

    /// The reply to the request with sequence number `seq`.
    pub fn reply(&self, seq: u32) -> Option<Reply> {
        self.replies
            .iter()
            .find(|(s, _)| *s == seq)
            .map(|&(_, r)| r)
    }

    /// Whether a fault event with `code` was received.
    pub fn faulted(&self, code: FaultCode) -> bool {
        self.events
            .iter()
            .any(|(_, e)| matches!(e, EventKind::Fault { code: c, .. } if *c == code))
    }

    /// Whether `kind` was received.
    pub fn has(&self, kind: EventKind) -> bool {
        self.events.iter().any(|(_, e)| *e == kind)
    }

    /// The phase changes received, in order (at most 12).
    pub fn phase_changes(&self) -> Vec<(Phase, Phase), 12> {
        let mut out = Vec::new();
        for (_, e) in &self.events {
            if let EventKind::PhaseChange { from, to } = e {
                let _ = out.push((*from, *to));
            }
        }
        out
    }
}

/// Firmware, plant, simulated hardware and the host's end of the link.
pub struct Run<P: Plant> {
    /// The unchanged firmware library.
    pub fw: Firmware,
    /// The simulated motor.
    pub plant: P,
    /// The hardware of the last tick.
    pub io: Io,
    /// The device's transmitter.
    pub tx: TxBuf,
    /// The device's receive queue.
    pub rx: RxQueue,
    /// Received bytes that did not fit the receive queue (the board's USB would hold
    /// them off; the harness counts them).
    pub rx_refused: u32,
    host: Decoder,
    /// The next host sequence number.
    pub host_seq: u32,
    /// Ticks run.
    pub tick: u32,
    /// Replaces the current reading when set (fault injection).
    pub current_override: Option<f32>,
    /// Added to the encoder count (fault injection).
    pub count_offset: i32,
    /// What the host received.
    pub log: DeviceLog,
    /// Lowest and highest plant speed seen, rad/s.
    pub min_omega: f32,
    /// See [`Run::min_omega`].
    pub max_omega: f32,
}

/// Ticks [`Run::command`] waits for a reply after the tick that received the request.
pub const REPLY_TICKS_MAX: u32 = 8;

/// The firmware as the board runs it: default parameters, the link's work spread
/// over ticks.
pub fn board_firmware() -> Firmware {
    let mut fw = Firmware::new(DeviceParams::mkr1000_default());
    fw.spread_link_work(true);
    fw
}

impl<P: Plant> Run<P> {
    /// A fresh device (default parameters) on `plant`.
    pub fn new(plant: P) -> Self {
        Self {
            fw: board_firmware(),
            plant,
            io: Io::default(),
            tx: TxBuf::new(),
            rx: ByteQueue::new(),
            rx_refused: 0,
            host: Decoder::new(),
            host_seq: 100,
            tick: 0,
            current_override: None,
            count_offset: 0,
            log: DeviceLog::default(),
            min_omega: 0.0,
            max_omega: 0.0,
        }
    }

    /// [`Run::new`] written field by field into `dst`, so that no temporary of the
    /// whole run (kilobytes) lands on the stack.
    ///
    /// # Safety
    /// `dst` is valid for writes and aligned; what it held is overwritten, not dropped.
    pub unsafe fn init(dst: *mut Self, plant: P) {
        use core::ptr::addr_of_mut;
        // SAFETY: the caller's guarantee, for each field.
        unsafe {
            addr_of_mut!((*dst).fw).write(board_firmware());
            addr_of_mut!((*dst).plant).write(plant);
            addr_of_mut!((*dst).io).write(Io::default());
            addr_of_mut!((*dst).tx).write(TxBuf::new());
            addr_of_mut!((*dst).rx).write(ByteQueue::new());
            addr_of_mut!((*dst).rx_refused).write(0);
            addr_of_mut!((*dst).host).write(Decoder::new());
            addr_of_mut!((*dst).host_seq).write(100);
            addr_of_mut!((*dst).tick).write(0);
            addr_of_mut!((*dst).current_override).write(None);
            addr_of_mut!((*dst).count_offset).write(0);
            addr_of_mut!((*dst).log).write(DeviceLog::default());
            addr_of_mut!((*dst).min_omega).write(0.0);
            addr_of_mut!((*dst).max_omega).write(0.0);
        }
    }

    /// The compiled-in configuration.
    pub fn default_config(&self) -> Config {
        self.fw.params().default_config
    }

    /// Frames `message` with the next host sequence number into `out`; returns the
    /// frame's length and its sequence number.
    pub fn frame(&mut self, message: &HostMessage, out: &mut [u8]) -> (usize, u32) {
        let seq = self.host_seq;
        self.host_seq = self.host_seq.wrapping_add(1);
        let n = encode_frame(seq, message, out).unwrap_or(0);
        (n, seq)
    }

    /// One tick: sensors from the plant, `rx` and the tick through `stepper`, the
    /// outputs to the plant, the period elapses, the host reads what was sent.
    /// Returns the stepper's cost.
    pub fn step(&mut self, rx: &[u8], stepper: &mut impl Stepper) -> u32 {
        self.io.counts = Counts(self.plant.count().wrapping_add(self.count_offset));
        self.io.amps = Amps(self.current_override.unwrap_or(self.plant.current_a()));
        if !self.rx.push(rx) {
            self.rx_refused += 1;
        }
        let cost = stepper.step(&mut self.fw, &mut self.rx, &mut self.io, &mut self.tx);
        self.plant
            .drive(self.io.driver.enabled, self.io.driver.volts);
        self.plant.advance();
        self.drain();
        self.tick += 1;
        let w = self.plant.omega();
        self.min_omega = self.min_omega.min(w);
        self.max_omega = self.max_omega.max(w);
        cost
    }

    /// `n` ticks with nothing received.
    pub fn ticks(&mut self, n: u32, stepper: &mut impl Stepper) {
        for _ in 0..n {
            self.step(&[], stepper);
        }
    }

    /// One tick that first receives `message`, then ticks until its reply is in (it
    /// goes out from the next tick: the board spreads the link's work, see
    /// [`board_firmware`]), at most [`REPLY_TICKS_MAX`]; returns the device's reply.
    pub fn command(&mut self, message: &HostMessage, stepper: &mut impl Stepper) -> Option<Reply> {
        let mut buf = [0u8; MAX_FRAME_LEN];
        let (n, seq) = self.frame(message, &mut buf);
        self.step(&buf[..n], stepper);
        for _ in 0..REPLY_TICKS_MAX {
            if self.log.reply(seq).is_some() {
                break;
            }
            self.step(&[], stepper);
        }
        self.log.reply(seq)
    }

    /// Runs until `phase` (true) or `max` ticks (false).
    pub fn run_until(&mut self, phase: Phase, max: u32, stepper: &mut impl Stepper) -> bool {
        for _ in 0..max {
            if self.fw.phase() == phase {
                return true;
            }
            self.step(&[], stepper);
        }
        self.fw.phase() == phase
    }

    // Not inlined: its decoded messages stay off the stack while the tick runs.
    #[inline(never)]
    fn drain(&mut self) {
        let Run { tx, host, log, .. } = self;
        let mut buf = [0u8; 256];
        loop {
            let n = tx.queue.pop_into(&mut buf);
            if n == 0 {
                break;
            }
            let mut input = &buf[..n];
            loop {
                match host.feed::<DeviceMessage>(input) {
                    FeedResult::Consumed => break,
                    FeedResult::Frame { frame, rest } => {
                        log.record(frame.seq, frame.message);
                        input = rest;
                    }
                    FeedResult::Error { rest, .. } => {
                        log.bad_frames += 1;
                        input = rest;
                    }
                }
            }
        }
    }
}

/// A spin-up request with the host tests' settling tolerance and hold time.
pub fn spin(target: f32, ramp: f32) -> HostMessage {
    HostMessage::SpinUp(SpinUp {
        target_rad_s: target,
        ramp_rad_s2: ramp,
        settle_tolerance_rad_s: 2.0,
        hold_ms: 20,
    })
}

/// Options of a run.
#[derive(Debug, Clone, Copy, Default)]
pub struct Options {
    /// Configure the speed gain with the wrong sign (a deliberately broken run).
    pub broken_gain: bool,
}

/// The experiment's configuration: the compiled-in gains (one sign flipped when
/// `opts.broken_gain`).
pub fn experiment_config(base: Config, opts: &Options) -> Config {
    Config {
        k1: if opts.broken_gain { -base.k1 } else { base.k1 },
        ..base
    }
}

/// Target speed of the experiment, rad/s.
pub const EXP_TARGET: f32 = 300.0;
/// Tick at which the experiment's Configure arrives: a host sends it once the
/// HelloAck of tick 0 is in, which the board sends at the end of tick 2 (it checks
/// the Hello in tick 0 and carries it out in tick 1: it spreads its link's work over
/// ticks, see [`board_firmware`]).
pub const EXP_CONFIGURE_TICK: u32 = 3;
/// Tick at which the experiment's SpinUp arrives, while the Configure is being
/// decoded (the board takes requests in order).
pub const EXP_SPIN_TICK: u32 = 5;
/// Tick at which the experiment's brake command arrives.
pub const EXP_BRAKE_TICK: u32 = 800;
/// Ticks of the experiment at most (it ends a few ticks after Idle).
pub const EXP_MAX_TICKS: u32 = 1500;
/// Every this many ticks the host sends a command (Ping, Heartbeat, GetStatus in
/// turn), so the tick path includes decoding one.
pub const EXP_COMMAND_EVERY: u32 = 40;
/// Ticks between trace lines.
pub const TRACE_EVERY: u32 = 10;

/// What a tick of the experiment did besides the control step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TickKind {
    /// Nothing else: no frame sent.
    Plain,
    /// Sent a telemetry batch.
    Telemetry,
    /// Sent an event (and the batch before it).
    Event,
    /// Received a command and answered it (and flushed the batch before the reply).
    Command,
}

impl TickKind {
    /// Every kind, in report order.
    pub const ALL: [TickKind; 4] = [
        TickKind::Plain,
        TickKind::Telemetry,
        TickKind::Event,
        TickKind::Command,
    ];

    /// The name in the report.
    pub const fn name(self) -> &'static str {
        match self {
            TickKind::Plain => "plain",
            TickKind::Telemetry => "telemetry",
            TickKind::Event => "event",
            TickKind::Command => "command",
        }
    }
}

fn event_name(kind: &EventKind) -> (&'static str, &'static str) {
    match kind {
        EventKind::PhaseChange { to, .. } => ("phase", to.name()),
        EventKind::Fault { code, .. } => ("fault", fault_name(*code)),
        EventKind::Settled { .. } => ("settled", "-"),
        EventKind::WatchdogExpired => ("watchdog", "-"),
        EventKind::FaultCleared => ("cleared", "-"),
    }
}

fn fault_name(code: FaultCode) -> &'static str {
    match code {
        FaultCode::Overspeed => "overspeed",
        FaultCode::Overcurrent => "overcurrent",
        FaultCode::Stall => "stall",
        FaultCode::Supply => "supply",
        FaultCode::Sensor => "sensor",
        FaultCode::EmergencyStop => "emergency_stop",
        FaultCode::ReverseMotion => "reverse_motion",
    }
}

/// The full experiment: Hello, Configure, a spin-up to [`EXP_TARGET`], hold, a
/// voltage-inversion (MaxEffort) brake at [`EXP_BRAKE_TICK`], back to Idle; a command
/// every [`EXP_COMMAND_EVERY`] ticks. Writes its trace (`T tick phase omega speed
/// volts current` every [`TRACE_EVERY`] ticks, `E tick tolerance kind what` per
/// event, the tolerance in ticks against the host's run) to
/// `trace` with `tag` first, and calls `cost(tick, instructions, kind)` for every tick.
pub fn experiment<P: Plant>(
    run: &mut Run<P>,
    opts: &Options,
    stepper: &mut impl Stepper,
    tag: &str,
    trace: &mut dyn Write,
    cost: &mut dyn FnMut(u32, u32, TickKind),
) -> Outcome {
    let mut buf = [0u8; MAX_FRAME_LEN];
    let config = experiment_config(run.default_config(), opts);
    let script = |tick: u32| -> Option<HostMessage> {
        Some(match tick {
            0 => HostMessage::Hello {
                protocol_version: u16::from(PROTOCOL_VERSION),
            },
            EXP_CONFIGURE_TICK => HostMessage::Configure(config),
            EXP_SPIN_TICK => spin(EXP_TARGET, 3000.0),
            EXP_BRAKE_TICK => HostMessage::Brake(Brake::MaxEffort),
            t if t % EXP_COMMAND_EVERY == 0 => match (t / EXP_COMMAND_EVERY) % 3 {
                0 => HostMessage::Ping { nonce: t },
                1 => HostMessage::Heartbeat,
                _ => HostMessage::GetStatus,
            },
            _ => return None,
        })
    };
    let mut seqs = [0u32; 4];
    let mut commands = 0u32;
    let mut peak_before_brake = 0.0f32;
    let mut speed_at_brake = 0.0f32;
    let mut first_brake_volts = 0.0f32;
    let mut braking = false;
    let mut idle_at = None;
    let mut events_seen = 0;
    while run.tick < EXP_MAX_TICKS {
        let tick = run.tick;
        let n = match script(tick) {
            Some(m) => {
                let (n, seq) = run.frame(&m, &mut buf);
                if let Some(slot) = seqs.get_mut(match tick {
                    0 => 0,
                    EXP_CONFIGURE_TICK => 1,
                    EXP_SPIN_TICK => 2,
                    EXP_BRAKE_TICK => 3,
                    _ => 4,
                }) {
                    *slot = seq;
                }
                commands += 1;
                n
            }
            None => 0,
        };
        let (batches, events) = (run.log.batches, run.log.events.len());
        let c = run.step(&buf[..n], stepper);
        let kind = if n > 0 {
            TickKind::Command
        } else if run.log.events.len() > events {
            TickKind::Event
        } else if run.log.batches > batches {
            TickKind::Telemetry
        } else {
            TickKind::Plain
        };
        cost(tick, c, kind);
        if tick < EXP_BRAKE_TICK {
            peak_before_brake = peak_before_brake.max(run.plant.omega());
            speed_at_brake = run.plant.omega();
        }
        if tick >= EXP_BRAKE_TICK && run.fw.phase() == Phase::Brake && !braking {
            // The Brake's first tick (it is carried out in the tick after its bytes).
            braking = true;
            first_brake_volts = run.io.driver.volts;
        }
        write_trace(run, tag, tick, events_seen, trace);
        events_seen = run.log.events.len();
        if tick > EXP_BRAKE_TICK && run.fw.phase() == Phase::Idle && idle_at.is_none() {
            idle_at = Some(tick);
        }
        if idle_at.is_some_and(|at| tick >= at + 20) {
            break;
        }
    }
    let seen = Seen {
        seqs,
        commands,
        peak_before_brake,
        speed_at_brake,
        first_brake_volts,
        idle_at,
        max_voltage_v: config.max_voltage_v,
    };
    experiment_verdict(run, &seen)
}

/// What the experiment saw, for its verdict.
struct Seen {
    seqs: [u32; 4],
    commands: u32,
    peak_before_brake: f32,
    speed_at_brake: f32,
    first_brake_volts: f32,
    idle_at: Option<u32>,
    max_voltage_v: f32,
}

/// Writes this tick's trace line (every [`TRACE_EVERY`] ticks) and its new events.
// Not inlined: float formatting stays off the stack while the tick runs.
#[inline(never)]
fn write_trace<P: Plant>(run: &Run<P>, tag: &str, tick: u32, seen: usize, trace: &mut dyn Write) {
    if tick % TRACE_EVERY == 0 {
        let _ = writeln!(
            trace,
            "{tag} T {tick} {} {} {} {} {}",
            run.fw.phase() as u8,
            run.plant.omega(),
            run.fw.speed_rad_s(),
            run.io.driver.volts,
            run.io.amps.0,
        );
    }
    for (index, kind) in run.log.events.iter().skip(seen) {
        let (what, which) = event_name(kind);
        let tol = match kind {
            EventKind::Settled { .. }
            | EventKind::PhaseChange {
                to: Phase::Idle, ..
            } => TOL_TICKS_THRESHOLD,
            _ => TOL_TICKS,
        };
        let _ = writeln!(trace, "{tag} E {index} {tol} {what} {which}");
    }
}

#[inline(never)]
fn experiment_verdict<P: Plant>(run: &Run<P>, seen: &Seen) -> Outcome {
    let Seen {
        seqs,
        commands,
        peak_before_brake,
        speed_at_brake,
        first_brake_volts,
        idle_at,
        max_voltage_v,
    } = *seen;
    let log = &run.log;
    ensure!(
        log.reply(seqs[0]) == Some(Reply::HelloAck(u16::from(PROTOCOL_VERSION))),
        "Hello: {:?}",
        log.reply(seqs[0])
    );
    ensure!(
        log.reply(seqs[1]) == Some(Reply::Ack),
        "Configure: {:?}",
        log.reply(seqs[1])
    );
    ensure!(
        log.reply(seqs[2]) == Some(Reply::Ack),
        "SpinUp: {:?}",
        log.reply(seqs[2])
    );
    ensure!(
        log.reply(seqs[3]) == Some(Reply::Ack),
        "Brake: {:?}",
        log.reply(seqs[3])
    );
    let changes = log.phase_changes();
    ensure!(
        changes[..]
            == [
                (Phase::Idle, Phase::SpinUp),
                (Phase::SpinUp, Phase::Hold),
                (Phase::Hold, Phase::Brake),
                (Phase::Brake, Phase::Idle),
            ],
        "phase changes {:?}",
        changes
    );
    let settled = log
        .events
        .iter()
        .any(|(t, e)| matches!(e, EventKind::Settled { .. }) && *t < EXP_BRAKE_TICK);
    ensure!(settled, "no Settled event before the brake");
    let overshoot = (peak_before_brake - EXP_TARGET) / EXP_TARGET * 100.0;
    ensure!(overshoot <= 1.0, "overshoot {} %", overshoot);
    ensure!(
        (speed_at_brake - EXP_TARGET).abs() <= 2.0,
        "speed {} rad/s at the brake, target {}",
        speed_at_brake,
        EXP_TARGET
    );
    ensure!(
        first_brake_volts == -max_voltage_v,
        "first brake tick applied {} V, not full inversion",
        first_brake_volts
    );
    ensure!(run.min_omega > -0.5, "reversed to {} rad/s", run.min_omega);
    let Some(idle_at) = idle_at else {
        return Err(fail("not back in Idle", run.fw.phase() as u32));
    };
    ensure!(
        idle_at - EXP_BRAKE_TICK < 1000,
        "brake took {} ticks",
        idle_at - EXP_BRAKE_TICK
    );
    ensure!(
        run.plant.omega().abs() < 2.0,
        "stopped at {} rad/s",
        run.plant.omega()
    );
    ensure!(
        run.fw.latched_faults() == 0,
        "faults latched: {:#x}",
        run.fw.latched_faults()
    );
    ensure!(!run.plant_enabled_in_idle(), "bridge still enabled in Idle");
    let c = run.fw.counters();
    ensure!(
        c.frames_received == commands && c.rejected() == 0,
        "{} commands, {} received, {} rejected",
        commands,
        c.frames_received,
        c.rejected()
    );
    ensure!(
        c.telemetry_dropped == 0 && run.tx.refused == 0 && run.rx_refused == 0,
        "telemetry dropped {}, frames refused {}, received bytes refused {}",
        c.telemetry_dropped,
        run.tx.refused,
        run.rx_refused
    );
    ensure!(
        // The last batch may still be filling.
        run.tick - log.samples < TELEMETRY_BATCH_MAX as u32
            && log.sample_gaps == 0
            && log.full_batches > 0,
        "{} samples in {} ticks, {} gaps, {} full batches",
        log.samples,
        run.tick,
        log.sample_gaps,
        log.full_batches
    );
    ensure!(
        log.bad_frames == 0 && log.seq_gaps == 0 && log.events_lost == 0,
        "device frames: {} bad, {} seq gaps, {} events lost",
        log.bad_frames,
        log.seq_gaps,
        log.events_lost
    );
    Ok(())
}

fn fail(what: &str, value: u32) -> Detail {
    let mut d = Detail::new();
    let _ = write!(d, "{what} ({value})");
    d
}

impl<P: Plant> Run<P> {
    fn plant_enabled_in_idle(&self) -> bool {
        self.fw.phase() == Phase::Idle && self.io.driver.enabled
    }

    /// Configures the defaults, spins up to `target` and waits for Hold.
    fn spinning(&mut self, target: f32, stepper: &mut impl Stepper) -> Outcome {
        let c = self.default_config();
        let r = self.command(&HostMessage::Configure(c), stepper);
        ensure!(r == Some(Reply::Ack), "Configure: {:?}", r);
        let r = self.command(&spin(target, 2000.0), stepper);
        ensure!(r == Some(Reply::Ack), "SpinUp: {:?}", r);
        ensure!(
            self.run_until(Phase::Hold, 2000, stepper),
            "no Hold (at {:?})",
            self.fw.phase()
        );
        Ok(())
    }

    /// Fault latched with `code`, outputs off on the next tick, SpinUp refused.
    fn tripped(&mut self, code: FaultCode, stepper: &mut impl Stepper) -> Outcome {
        ensure!(
            self.fw.phase() == Phase::Fault,
            "phase {:?}, not Fault",
            self.fw.phase()
        );
        ensure!(
            self.fw.latched_faults() & code.bit() != 0,
            "latched {:#x}",
            self.fw.latched_faults()
        );
        self.ticks(1, stepper);
        ensure!(
            !self.io.driver.enabled && self.io.driver.volts == 0.0,
            "outputs on in Fault: {} V",
            self.io.driver.volts
        );
        // The event goes out at most a tick after the fault (the link's work is
        // spread over ticks).
        ensure!(self.log.faulted(code), "no Fault event for {:?}", code);
        let r = self.command(&spin(10.0, 10.0), stepper);
        ensure!(
            r == Some(Reply::Nack(NackReason::Faulted)),
            "SpinUp in Fault: {:?}",
            r
        );
        Ok(())
    }
}

/// Every safety trip, in the order of `FaultCode::ALL` (the sensor trip twice: a NaN
/// current and an encoder jump).
pub const TRIPS: [&str; 7] = [
    "trip_overspeed",
    "trip_overcurrent",
    "trip_stall",
    "trip_supply",
    "trip_sensor_nan",
    "trip_sensor_encoder",
    "trip_emergency_stop",
];

/// Runs trip `which` (an index into [`TRIPS`]) on a fresh run.
pub fn trip<P: Plant>(run: &mut Run<P>, which: usize, stepper: &mut impl Stepper) -> Outcome {
    match which {
        0 => {
            run.spinning(100.0, stepper)?;
            let max = run.default_config().max_speed_rad_s;
            run.plant.set_omega(max + 20.0);
            run.ticks(20, stepper);
            run.tripped(FaultCode::Overspeed, stepper)
        }
        1 => {
            run.spinning(100.0, stepper)?;
            run.current_override = Some(run.default_config().max_current_a + 0.5);
            run.ticks(1, stepper);
            run.tripped(FaultCode::Overcurrent, stepper)
        }
        2 => {
            let c = run.default_config();
            run.command(&HostMessage::Configure(c), stepper);
            run.plant.lock(true);
            run.command(&spin(300.0, 1e9), stepper);
            run.ticks(100, stepper);
            ensure!(
                run.fw.phase() != Phase::Fault,
                "stall tripped before its window"
            );
            run.ticks(1000, stepper);
            run.tripped(FaultCode::Stall, stepper)
        }
        3 => {
            run.spinning(100.0, stepper)?;
            let limit = run.fw.params().limits.supply_current_a;
            run.current_override = Some(limit + 0.5);
            run.ticks(50, stepper);
            ensure!(
                run.fw.phase() == Phase::Hold,
                "a 25 ms overload tripped ({:?})",
                run.fw.phase()
            );
            run.ticks(600, stepper);
            run.tripped(FaultCode::Supply, stepper)
        }
        4 => {
            run.spinning(100.0, stepper)?;
            run.current_override = Some(f32::NAN);
            run.ticks(1, stepper);
            run.tripped(FaultCode::Sensor, stepper)
        }
        5 => {
            run.spinning(100.0, stepper)?;
            run.count_offset = 1_000_000;
            run.ticks(1, stepper);
            run.tripped(FaultCode::Sensor, stepper)
        }
        _ => {
            run.spinning(150.0, stepper)?;
            let r = run.command(&HostMessage::EmergencyStop, stepper);
            ensure!(r == Some(Reply::Ack), "EmergencyStop: {:?}", r);
            run.tripped(FaultCode::EmergencyStop, stepper)?;
            let r = run.command(&HostMessage::ClearFault, stepper);
            ensure!(
                r == Some(Reply::Nack(NackReason::InvalidInState)),
                "ClearFault while spinning: {:?}",
                r
            );
            run.plant.set_omega(0.0);
            run.ticks(40, stepper);
            let r = run.command(&HostMessage::ClearFault, stepper);
            ensure!(r == Some(Reply::Ack), "ClearFault at rest: {:?}", r);
            ensure!(
                run.fw.phase() == Phase::Idle && run.fw.latched_faults() == 0,
                "after ClearFault: {:?}, latched {:#x}",
                run.fw.phase(),
                run.fw.latched_faults()
            );
            // The event follows the Ack, a tick later.
            run.ticks(1, stepper);
            ensure!(run.log.has(EventKind::FaultCleared), "no FaultCleared");
            Ok(())
        }
    }
}

/// The reverse-motion trip: the encoder's reading negated (channels swapped, through
/// the count injection: the offset is minus twice the count on every tick) under a
/// spin-up to 300 rad/s. Closed loop sees the wheel turn backwards as it speeds up and
/// applies more voltage; the trip latches within its 50 ms window, with the wheel well
/// below the target, where without it the wheel would run up to the overspeed trip.
pub fn reverse_motion<P: Plant>(run: &mut Run<P>, stepper: &mut impl Stepper) -> Outcome {
    let c = run.default_config();
    let r = run.command(&HostMessage::Configure(c), stepper);
    ensure!(r == Some(Reply::Ack), "Configure: {:?}", r);
    run.count_offset = run.plant.count().wrapping_mul(-2);
    let r = run.command(&spin(300.0, 1000.0), stepper);
    ensure!(r == Some(Reply::Ack), "SpinUp: {:?}", r);
    let mut ticks = 0u32;
    while run.fw.phase() != Phase::Fault && ticks < 2000 {
        run.count_offset = run.plant.count().wrapping_mul(-2);
        run.step(&[], stepper);
        ticks += 1;
    }
    ensure!(
        ticks > 100,
        "tripped after {} ticks, inside its 100-tick window",
        ticks
    );
    ensure!(
        run.max_omega < 200.0,
        "the wheel reached {} rad/s before the trip",
        run.max_omega
    );
    run.count_offset = 0;
    run.tripped(FaultCode::ReverseMotion, stepper)
}

/// The watchdog: heartbeats every 40 ms keep a 50 ms watchdog fed for a second;
/// then silence stops the run on exactly the 100th silent tick, and it returns to
/// Idle without reversing.
pub fn watchdog<P: Plant>(run: &mut Run<P>, stepper: &mut impl Stepper) -> Outcome {
    let c = Config {
        watchdog_timeout_ms: 50,
        ..run.default_config()
    };
    let r = run.command(&HostMessage::Configure(c), stepper);
    ensure!(r == Some(Reply::Ack), "Configure: {:?}", r);
    let r = run.command(&spin(120.0, 2000.0), stepper);
    ensure!(r == Some(Reply::Ack), "SpinUp: {:?}", r);
    let mut fed_at = 0;
    for _ in 0..25 {
        run.ticks(79, stepper);
        // The Heartbeat is checked in the tick its bytes arrive and carried out in
        // the next.
        fed_at = run.tick + 1;
        let r = run.command(&HostMessage::Heartbeat, stepper);
        ensure!(r == Some(Reply::Ack), "Heartbeat: {:?}", r);
    }
    ensure!(
        run.fw.phase() == Phase::Hold,
        "fed run left Hold: {:?}",
        run.fw.phase()
    );
    ensure!(
        !run.log.has(EventKind::WatchdogExpired),
        "expired while fed"
    );
    // The heartbeat's own tick was the first silent one (its Ack came a tick later).
    run.ticks((fed_at + 99).saturating_sub(run.tick), stepper);
    ensure!(
        run.fw.phase() == Phase::Hold,
        "stopped early: {:?}",
        run.fw.phase()
    );
    run.ticks(1, stepper);
    ensure!(
        run.fw.phase() == Phase::Stopping,
        "100th silent tick: {:?}",
        run.fw.phase()
    );
    // Its event goes out from the next tick (the link's work is spread).
    run.ticks(1, stepper);
    ensure!(
        run.log.has(EventKind::WatchdogExpired),
        "no WatchdogExpired event"
    );
    ensure!(
        run.run_until(Phase::Idle, 4000, stepper),
        "no Idle after the stop"
    );
    // The last phase change goes out a tick later.
    run.ticks(1, stepper);
    ensure!(run.min_omega > -0.5, "reversed to {}", run.min_omega);
    let changes = run.log.phase_changes();
    ensure!(
        changes[changes.len().saturating_sub(2)..]
            == [
                (Phase::Hold, Phase::Stopping),
                (Phase::Stopping, Phase::Idle)
            ],
        "phase changes {:?}",
        changes
    );
    Ok(())
}

/// Frames in the link burst.
pub const BURST_FRAMES: u32 = 14;
/// Longest burst, bytes.
pub const BURST_MAX: usize = 1024;

/// What the link must count from the burst.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BurstCounts {
    /// Rejected frames, all causes.
    pub rejected: u32,
    /// Of them, oversize runs.
    pub oversize: u32,
    /// Of them, CRC-valid frames that are no message (each answered by a Nack).
    pub undecodable: u32,
}

/// Deterministic garbage: a small linear congruential generator.
struct Lcg(u32);
impl Lcg {
    fn next(&mut self) -> u8 {
        self.0 = self.0.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        (self.0 >> 24) as u8
    }
}

/// Builds the link burst into `out`: [`BURST_FRAMES`] Pings (nonce k) with garbage
/// before each, cycling through: none, line noise ended by a delimiter, extra
/// delimiters, a corrupted copy of a frame, an oversize run, a CRC-valid frame that
/// is no message, a truncated frame. Returns its length and what the device must
/// count.
#[inline(never)]
pub fn burst(out: &mut [u8; BURST_MAX]) -> (usize, BurstCounts) {
    let mut len = 0;
    let mut expect = BurstCounts::default();
    let mut rng = Lcg(0x1234_5678);
    let mut frame = [0u8; MAX_FRAME_LEN];
    let mut push = |bytes: &[u8], len: &mut usize| {
        if let Some(room) = out.get_mut(*len..*len + bytes.len()) {
            room.copy_from_slice(bytes);
        }
        *len += bytes.len();
    };
    for k in 0..BURST_FRAMES {
        let seq = 1000 + k;
        let n = encode_frame(seq, &HostMessage::Ping { nonce: k }, &mut frame).unwrap_or(0);
        match k % 7 {
            1 => {
                for _ in 0..(5 + k as usize * 3) {
                    let b = rng.next();
                    push(&[if b == 0 { 0x5a } else { b }], &mut len);
                }
                push(&[0], &mut len);
                expect.rejected += 1;
            }
            2 => push(&[0, 0, 0], &mut len),
            3 => {
                let mut bad = frame;
                bad[n / 2] ^= 0x55;
                if bad[n / 2] == 0 {
                    bad[n / 2] = 0x33;
                }
                push(&bad[..n], &mut len);
                expect.rejected += 1;
            }
            4 => {
                push(&[0x7f; MAX_FRAME_LEN + 8], &mut len);
                push(&[0], &mut len);
                expect.rejected += 1;
                expect.oversize += 1;
            }
            5 => {
                let mut junk = [0u8; MAX_FRAME_LEN];
                let m = encode_frame(seq, &(0xffu8, 0xffu8), &mut junk).unwrap_or(0);
                push(&junk[..m], &mut len);
                expect.rejected += 1;
                expect.undecodable += 1;
            }
            6 => {
                push(&frame[..n / 2], &mut len);
                push(&[0], &mut len);
                expect.rejected += 1;
            }
            _ => {}
        }
        push(&frame[..n], &mut len);
    }
    (len, expect)
}

/// The link decodes a burst of frames with garbage between them, fed in 64-byte
/// chunks (a USB full-speed packet) across ticks: every Ping answered in order,
/// every garbage run counted once, the undecodable frame answered with a Nack.
pub fn link_burst<P: Plant>(
    run: &mut Run<P>,
    stepper: &mut impl Stepper,
    bytes: &mut [u8; BURST_MAX],
) -> Outcome {
    let (len, expect) = burst(bytes);
    ensure!(len <= BURST_MAX, "burst of {} B", len);
    // 64 bytes a tick, as far as the firmware can keep them (the board's receive
    // queue holds the rest), until all are decoded.
    let mut rest = &bytes[..len.min(BURST_MAX)];
    for _ in 0..4 * BURST_MAX {
        let n = rest.len().min(64).min(run.fw.receive_room());
        let (now, later) = rest.split_at(n);
        run.step(now, stepper);
        rest = later;
        if rest.is_empty() && run.fw.received_bytes_waiting() == 0 && run.fw.link_decoder_idle() {
            break;
        }
    }
    ensure!(rest.is_empty(), "{} bytes never handed over", rest.len());
    ensure!(
        run.fw.received_bytes_dropped() == 0,
        "{} bytes dropped",
        run.fw.received_bytes_dropped()
    );
    // The replies go out one a tick.
    run.ticks(2 * BURST_FRAMES, stepper);
    let c = *run.fw.counters();
    ensure!(
        c.frames_received == BURST_FRAMES,
        "{} of {} frames received",
        c.frames_received,
        BURST_FRAMES
    );
    let got = BurstCounts {
        rejected: c.rejected(),
        oversize: c.oversize,
        undecodable: c.undecodable,
    };
    ensure!(got == expect, "counted {:?}, expected {:?}", got, expect);
    let mut nonce = 0;
    for (seq, reply) in &run.log.replies {
        match reply {
            Reply::Pong(n) => {
                ensure!(
                    *n == nonce && *seq == 1000 + nonce,
                    "Pong {} (seq {}), expected {}",
                    n,
                    seq,
                    nonce
                );
                nonce += 1;
            }
            Reply::Nack(NackReason::Undecodable) if *seq == 0 => {}
            other => return Err(fail_reply(*seq, other)),
        }
    }
    ensure!(nonce == BURST_FRAMES, "{} Pongs", nonce);
    let nacks = run.log.replies.len() as u32 - nonce;
    ensure!(
        nacks == expect.undecodable,
        "{} Nacks for {} undecodable frames",
        nacks,
        expect.undecodable
    );
    Ok(())
}

fn fail_reply(seq: u32, reply: &Reply) -> Detail {
    let mut d = Detail::new();
    let _ = write!(d, "unexpected reply {reply:?} to seq {seq}");
    d
}

/// A full telemetry batch of plausible samples, starting at tick `first`.
pub fn full_batch(first: u32) -> TelemetryBatch {
    let mut batch = TelemetryBatch::default();
    for k in 0..TELEMETRY_BATCH_MAX as u32 {
        let index = first + k;
        let _ = batch.samples.push(Sample {
            index,
            time_us: u64::from(index) * 500,
            speed_rad_s: 299.5 + k as f32 * 0.125,
            current_a: -3.375 + k as f32 * 0.01,
            voltage_v: -24.0,
            reference_rad_s: 300.0,
            phase: Phase::Brake,
        });
    }
    batch
}

/// The telemetry frame of a full batch: encodes within [`MAX_FRAME_LEN`] and decodes
/// back to the same samples; and the firmware itself sent full batches in `log`.
pub fn telemetry_encode(out: &mut [u8; MAX_FRAME_LEN]) -> Outcome {
    // Large indices and times: the longest varints a long run produces.
    let batch = full_batch(4_000_000_000);
    let message = DeviceMessage::Telemetry(batch.clone());
    let n = encode_frame(77, &message, out);
    ensure!(n.is_ok(), "encode: {:?}", n);
    let n = n.unwrap_or(0);
    ensure!(n <= MAX_FRAME_LEN, "frame of {} B", n);
    let mut decoder = Decoder::new();
    match decoder.feed::<DeviceMessage>(&out[..n]) {
        FeedResult::Frame { frame, rest } => {
            ensure!(rest.is_empty(), "{} bytes after the frame", rest.len());
            ensure!(frame.seq == 77, "seq {}", frame.seq);
            ensure!(
                frame.message == message,
                "decoded batch differs from the encoded one"
            );
        }
        FeedResult::Error { error, .. } => return Err(fail_error(error)),
        FeedResult::Consumed => return Err(fail("frame not delimited", n as u32)),
    }
    Ok(())
}

fn fail_error(error: hopbench_protocol::FrameError) -> Detail {
    let mut d = Detail::new();
    let _ = write!(d, "decode: {error:?}");
    d
}
