//! Test bench for the firmware: the paper's DC motor discretized by a zero-order hold,
//! an encoder and current sensor on it, and a transmit buffer that decodes what the
//! firmware sends. Time advances only through `Bench::tick`.
#![allow(dead_code)]

use hopbench_firmware::{CurrentSensor, DeviceParams, Encoder, Firmware, MotorDriver, Transmit};
use hopbench_protocol::{
    frame::encode_frame_vec, Config, Decoder, DeviceMessage, EventKind, HostMessage, Phase, Sample,
    TelemetryBatch,
};

/// The paper's "Estimated parameters of the motor".
pub const J: f64 = 3.42e-5;
pub const B: f64 = 2.20e-5;
pub const KE: f64 = 47.96e-3;
pub const L: f64 = 7.75e-3;
pub const R: f64 = 11.36;

/// Zero-order-hold discretization of x = [omega, i] for a period `ts`, by the closed
/// form of the 2x2 matrix exponential (the eigenvalues here are real and distinct).
pub fn zoh(ts: f64) -> ([[f64; 2]; 2], [f64; 2]) {
    let a = [[-B / J, KE / J], [-KE / L, -R / L]];
    let tr = a[0][0] + a[1][1];
    let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
    let disc = (tr * tr / 4.0 - det).sqrt();
    let (l1, l2) = (tr / 2.0 + disc, tr / 2.0 - disc);
    let (e1, e2) = ((l1 * ts).exp(), (l2 * ts).exp());
    let c0 = (l1 * e2 - l2 * e1) / (l1 - l2);
    let c1 = (e1 - e2) / (l1 - l2);
    let phi = [
        [c0 + c1 * a[0][0], c1 * a[0][1]],
        [c1 * a[1][0], c0 + c1 * a[1][1]],
    ];
    // Gamma = A^-1 (Phi - I) B with B = [0, 1/L].
    let m = [[phi[0][0] - 1.0, phi[0][1]], [phi[1][0], phi[1][1] - 1.0]];
    let mb = [m[0][1] / L, m[1][1] / L];
    let gamma = [
        (a[1][1] * mb[0] - a[0][1] * mb[1]) / det,
        (-a[1][0] * mb[0] + a[0][0] * mb[1]) / det,
    ];
    (phi, gamma)
}

/// The simulated flywheel, bridge, encoder and current sensor.
pub struct Plant {
    pub phi: [[f64; 2]; 2],
    pub gamma: [f64; 2],
    pub ts: f64,
    pub omega: f64,
    pub current: f64,
    pub angle: f64,
    pub cpr: f64,
    pub enabled: bool,
    pub volts: f64,
    /// Replaces the current reading when set (fault injection).
    pub current_override: Option<f32>,
    /// Added to the encoder count (fault injection).
    pub count_offset: i32,
    /// Holds the rotor (stall injection).
    pub locked: bool,
    pub min_omega: f64,
}

impl Plant {
    pub fn new(params: &DeviceParams) -> Self {
        let ts = params.sample_time_us as f64 * 1e-6;
        let (phi, gamma) = zoh(ts);
        Self {
            phi,
            gamma,
            ts,
            omega: 0.0,
            current: 0.0,
            angle: 0.0,
            cpr: params.counts_per_rev as f64,
            enabled: false,
            volts: 0.0,
            current_override: None,
            count_offset: 0,
            locked: false,
            min_omega: 0.0,
        }
    }

    /// Advances one period with the voltage applied at its start.
    pub fn advance(&mut self) {
        let (w, i) = (self.omega, self.current);
        if self.enabled {
            let v = self.volts;
            self.omega = self.phi[0][0] * w + self.phi[0][1] * i + self.gamma[0] * v;
            self.current = self.phi[1][0] * w + self.phi[1][1] * i + self.gamma[1] * v;
        } else {
            // Bridge off: no current, the flywheel coasts against friction.
            self.current = 0.0;
            self.omega = w * (-B / J * self.ts).exp();
        }
        if self.locked {
            self.omega = 0.0;
        }
        self.angle += 0.5 * (w + self.omega) * self.ts;
        self.min_omega = self.min_omega.min(self.omega);
    }
}

impl MotorDriver for Plant {
    fn set_voltage(&mut self, volts: f32) {
        self.volts = volts as f64;
    }
    fn set_enabled(&mut self, enabled: bool) {
        self.enabled = enabled;
    }
}

impl Encoder for Plant {
    fn count(&mut self) -> i32 {
        let c = (self.angle * self.cpr / (2.0 * std::f64::consts::PI)).floor() as i64;
        (c as i32).wrapping_add(self.count_offset)
    }
}

impl CurrentSensor for Plant {
    fn current_a(&mut self) -> f32 {
        self.current_override.unwrap_or(self.current as f32)
    }
}

/// A transmit buffer of bounded size that decodes what it receives.
pub struct Wire {
    pub capacity: usize,
    pub bytes: Vec<u8>,
    decoder: Decoder,
    pub received: Vec<(u32, DeviceMessage)>,
    pub refused: usize,
}

impl Wire {
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity,
            bytes: Vec::new(),
            decoder: Decoder::new(),
            received: Vec::new(),
            refused: 0,
        }
    }

    /// Hands everything sent so far to the "host" (empties the buffer).
    pub fn drain(&mut self) {
        let bytes = std::mem::take(&mut self.bytes);
        let received = &mut self.received;
        self.decoder.feed_all::<DeviceMessage>(&bytes, |r| match r {
            Ok(f) => received.push((f.seq, f.message)),
            Err(e) => panic!("device sent a bad frame: {e}"),
        });
    }
}

impl Transmit for Wire {
    fn free(&self) -> usize {
        self.capacity.saturating_sub(self.bytes.len())
    }
    fn send(&mut self, frame: &[u8]) -> bool {
        if frame.len() > self.free() {
            self.refused += 1;
            return false;
        }
        self.bytes.extend_from_slice(frame);
        true
    }
}

/// Ticks [`Bench::send`] waits for a reply when the link's work is spread.
pub const REPLY_TICKS_MAX: usize = 8;

/// Firmware, plant and wire together; the host side sends frames with its own seq.
pub struct Bench {
    pub fw: Firmware,
    pub plant: Plant,
    pub wire: Wire,
    pub host_seq: u32,
}

impl Bench {
    pub fn new() -> Self {
        Self::with_params(DeviceParams::mkr1000_default())
    }

    pub fn with_params(params: DeviceParams) -> Self {
        let plant = Plant::new(&params);
        Self {
            fw: Firmware::new(params),
            plant,
            wire: Wire::new(1 << 20),
            host_seq: 100,
        }
    }

    /// One control period: the firmware reads and drives the plant, then it moves.
    pub fn tick(&mut self) {
        let Bench {
            fw, plant, wire, ..
        } = self;
        // The plant implements every hardware trait; split the borrows through copies.
        let mut enc = EncoderView(plant.count());
        let mut cur = CurrentView(plant.current_a());
        fw.tick(plant, &mut enc, &mut cur, wire);
        plant.advance();
        wire.drain();
    }

    pub fn ticks(&mut self, n: usize) {
        for _ in 0..n {
            self.tick();
        }
    }

    /// A bench whose firmware spreads its link's work over ticks, as the board's does
    /// (`Firmware::spread_link_work`).
    pub fn spread() -> Self {
        let mut b = Self::new();
        b.fw.spread_link_work(true);
        b
    }

    /// Sends one host message and returns the device's reply to it (ticking until it
    /// is in, at most [`REPLY_TICKS_MAX`] ticks, when the link's work is spread).
    pub fn send(&mut self, msg: HostMessage) -> DeviceMessage {
        let seq = self.host_seq;
        self.host_seq += 1;
        let frame = encode_frame_vec(seq, &msg).unwrap();
        let before = self.wire.received.len();
        self.fw.receive(&frame, &mut self.wire);
        self.wire.drain();
        for _ in 0..=REPLY_TICKS_MAX {
            if let Some(m) = self.wire.received[before..]
                .iter()
                .map(|(_, m)| m)
                .find(|m| reply_seq(m) == Some(seq))
            {
                return m.clone();
            }
            self.tick();
        }
        panic!("no reply to {msg:?}")
    }

    pub fn configure(&mut self, config: Config) {
        let r = self.send(HostMessage::Configure(config));
        assert!(matches!(r, DeviceMessage::Ack { .. }), "{r:?}");
    }

    pub fn default_config(&self) -> Config {
        self.fw.params().default_config
    }

    pub fn events(&self) -> Vec<EventKind> {
        self.wire
            .received
            .iter()
            .filter_map(|(_, m)| match m {
                DeviceMessage::Event(e) => Some(e.kind),
                _ => None,
            })
            .collect()
    }

    pub fn phase_changes(&self) -> Vec<(Phase, Phase)> {
        self.events()
            .into_iter()
            .filter_map(|k| match k {
                EventKind::PhaseChange { from, to } => Some((from, to)),
                _ => None,
            })
            .collect()
    }

    pub fn samples(&self) -> Vec<Sample> {
        self.wire
            .received
            .iter()
            .filter_map(|(_, m)| match m {
                DeviceMessage::Telemetry(TelemetryBatch { samples }) => Some(samples.clone()),
                _ => None,
            })
            .flatten()
            .collect()
    }

    /// Runs until `phase` or `max` ticks; returns the ticks run.
    pub fn run_until(&mut self, phase: Phase, max: usize) -> usize {
        for n in 0..max {
            if self.fw.phase() == phase {
                return n;
            }
            self.tick();
        }
        panic!(
            "phase {phase:?} not reached in {max} ticks (at {:?})",
            self.fw.phase()
        );
    }

    /// Ticks until the firmware is configured, fewer than `max` ticks; returns how
    /// many it took (panics, naming `max`, if it is not).
    pub fn tick_until_configured(&mut self, max: usize) -> usize {
        let mut ticks = 0;
        while !self.fw.configured() {
            self.tick();
            ticks += 1;
            assert!(ticks < max, "not configured after {ticks} ticks");
        }
        ticks
    }
}

pub struct EncoderView(pub i32);
impl Encoder for EncoderView {
    fn count(&mut self) -> i32 {
        self.0
    }
}
pub struct CurrentView(pub f32);
impl CurrentSensor for CurrentView {
    fn current_a(&mut self) -> f32 {
        self.0
    }
}

/// The request sequence number a reply carries.
pub fn reply_seq(m: &DeviceMessage) -> Option<u32> {
    match m {
        DeviceMessage::Ack { seq } | DeviceMessage::Nack { seq, .. } => Some(*seq),
        DeviceMessage::Pong { seq, .. } => Some(*seq),
        DeviceMessage::HelloAck(h) => Some(h.seq),
        DeviceMessage::Status(s) => Some(s.seq),
        _ => None,
    }
}

pub fn spin(target: f32, ramp: f32) -> HostMessage {
    HostMessage::SpinUp(hopbench_protocol::SpinUp {
        target_rad_s: target,
        ramp_rad_s2: ramp,
        settle_tolerance_rad_s: 2.0,
        hold_ms: 20,
    })
}

/// The motor driver as the firmware left it after its last tick.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
pub struct Bridge {
    pub enabled: bool,
    pub volts: f32,
}

impl MotorDriver for Bridge {
    fn set_voltage(&mut self, volts: f32) {
        self.volts = volts;
    }
    fn set_enabled(&mut self, enabled: bool) {
        self.enabled = enabled;
    }
}

/// The firmware with scripted sensors: a wheel turning at a set number of encoder
/// counts per estimator window (so the speed estimate is an exact multiple of its
/// resolution once the speed has been steady for two windows), jumps of the encoder
/// and a set current. Nothing moves unless the test says so, which makes the tick on
/// which a safety window closes exact.
pub struct Rig {
    pub fw: Firmware,
    pub bridge: Bridge,
    pub wire: Wire,
    pub host_seq: u32,
    /// Wheel speed, encoder counts per estimator window.
    pub counts_per_window: i64,
    /// Wheel position in 1/WINDOW counts.
    position: i64,
    /// Motor current reported to the firmware, A.
    pub current: f32,
}

impl Rig {
    pub fn new() -> Self {
        Self::with_params(DeviceParams::mkr1000_default())
    }

    pub fn with_params(params: DeviceParams) -> Self {
        Self {
            fw: Firmware::new(params),
            bridge: Bridge::default(),
            wire: Wire::new(1 << 20),
            host_seq: 1,
            counts_per_window: 0,
            position: 0,
            current: 0.0,
        }
    }

    /// The wheel's encoder count now.
    pub fn wheel_count(&self) -> i32 {
        self.position
            .div_euclid(hopbench_firmware::estimator::WINDOW as i64) as i32
    }

    pub fn tick(&mut self) {
        self.position += self.counts_per_window;
        let mut enc = EncoderView(self.wheel_count());
        let mut cur = CurrentView(self.current);
        self.fw
            .tick(&mut self.bridge, &mut enc, &mut cur, &mut self.wire);
        self.wire.drain();
    }

    pub fn ticks(&mut self, n: usize) {
        for _ in 0..n {
            self.tick();
        }
    }

    /// Moves the encoder on by `counts` at once (the wheel keeps its speed): the
    /// next tick's step is this many counts more than the wheel's own.
    pub fn jump(&mut self, counts: i64) {
        self.position += counts * hopbench_firmware::estimator::WINDOW as i64;
    }

    /// Sets the wheel speed in counts per window, changing it every window by at
    /// most `step` and half what is left (the estimate leads the window mean by half
    /// the change, so it never passes the final speed), then runs two more windows so
    /// the estimate is exactly `counts_per_window` resolutions.
    pub fn spin_wheel_to(&mut self, counts_per_window: i64, step: i64) {
        let w = hopbench_firmware::estimator::WINDOW;
        while self.counts_per_window != counts_per_window {
            // At most half the rest: the lead never reaches the final speed.
            let rest = counts_per_window - self.counts_per_window;
            let d = (rest / 2).clamp(-step, step);
            let d = if d == 0 { rest.signum() } else { d };
            self.counts_per_window += d;
            self.ticks(w);
        }
        self.ticks(2 * w);
    }

    /// Speed of `counts` counts per window as the firmware computes it, rad/s.
    pub fn speed_of(&self, counts: i64) -> f32 {
        counts as f32 * self.fw.speed_resolution_rad_s()
    }

    /// Sends one host message as a frame and returns the reply carrying its seq.
    pub fn send(&mut self, msg: HostMessage) -> DeviceMessage {
        let seq = self.host_seq;
        self.host_seq += 1;
        let frame = encode_frame_vec(seq, &msg).unwrap();
        let before = self.wire.received.len();
        self.fw.receive(&frame, &mut self.wire);
        self.wire.drain();
        self.wire.received[before..]
            .iter()
            .map(|(_, m)| m.clone())
            .find(|m| reply_seq(m) == Some(seq))
            .unwrap_or_else(|| panic!("no reply to {msg:?}"))
    }

    /// Sends a message that must be accepted.
    pub fn accept(&mut self, msg: HostMessage) {
        let r = self.send(msg.clone());
        assert!(matches!(r, DeviceMessage::Ack { .. }), "{msg:?}: {r:?}");
    }

    pub fn events(&self) -> Vec<EventKind> {
        self.wire
            .received
            .iter()
            .filter_map(|(_, m)| match m {
                DeviceMessage::Event(e) => Some(e.kind),
                _ => None,
            })
            .collect()
    }

    /// The fault events reported so far, in order.
    pub fn faults(&self) -> Vec<(hopbench_protocol::FaultCode, f32)> {
        self.events()
            .into_iter()
            .filter_map(|k| match k {
                EventKind::Fault { code, value } => Some((code, value)),
                _ => None,
            })
            .collect()
    }
}

/// The phases in which the bridge drives the motor, as a test enters them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Moving {
    SpinUp,
    Hold,
    BrakeRamp,
    BrakeMaxEffort,
    /// A controlled stop from Hold.
    Stopping,
}

/// The phases a host command puts in motion, both kinds of brake.
pub const MOVING: [Moving; 4] = [
    Moving::SpinUp,
    Moving::Hold,
    Moving::BrakeRamp,
    Moving::BrakeMaxEffort,
];

/// Every phase with the bridge driving: the moving ones and a controlled stop.
pub const DRIVEN: [Moving; 5] = [
    Moving::SpinUp,
    Moving::Hold,
    Moving::BrakeRamp,
    Moving::BrakeMaxEffort,
    Moving::Stopping,
];

impl Moving {
    pub fn phase(self) -> Phase {
        match self {
            Moving::SpinUp => Phase::SpinUp,
            Moving::Hold => Phase::Hold,
            Moving::BrakeRamp | Moving::BrakeMaxEffort => Phase::Brake,
            Moving::Stopping => Phase::Stopping,
        }
    }
}

impl Rig {
    /// The default configuration with a watchdog of ten minutes, longer than any
    /// test, so that only the check under test can stop a run.
    pub fn quiet_config(&self) -> Config {
        Config {
            watchdog_timeout_ms: 600_000,
            ..self.fw.params().default_config
        }
    }

    /// Configures `config` and enters `m` whatever the wheel does: SpinUp towards
    /// 90 % of the overspeed threshold at 10 rad/s^2 (seconds of SpinUp), Hold one
    /// tick after a step SpinUp to that target, Brake from that Hold (a 20 s ramp or
    /// maximum effort), Stopping by a Stop from that Hold (a stop that lasts while the
    /// wheel turns). Returns in the phase, no tick run since a Brake, Stop or SpinUp
    /// command.
    pub fn enter(&mut self, m: Moving, config: Config) {
        self.accept(HostMessage::Configure(config));
        let target = 0.9 * config.max_speed_rad_s;
        let spin = |ramp_rad_s2| {
            HostMessage::SpinUp(hopbench_protocol::SpinUp {
                target_rad_s: target,
                ramp_rad_s2,
                settle_tolerance_rad_s: 2.0,
                hold_ms: 0,
            })
        };
        if m == Moving::SpinUp {
            self.accept(spin(10.0));
        } else {
            self.accept(spin(1e9));
            self.tick();
            assert_eq!(self.fw.phase(), Phase::Hold);
        }
        match m {
            Moving::BrakeRamp => self.accept(HostMessage::Brake(hopbench_protocol::Brake::Ramp {
                duration_us: 20_000_000,
            })),
            Moving::BrakeMaxEffort => {
                self.accept(HostMessage::Brake(hopbench_protocol::Brake::MaxEffort))
            }
            Moving::Stopping => self.accept(HostMessage::Stop),
            _ => {}
        }
        assert_eq!(self.fw.phase(), m.phase());
    }
}
