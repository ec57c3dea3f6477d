//! The link: replies carry the request's seq, counters, telemetry, a full transmitter;
//! then sessions of valid frames, with line noise between some, on the simulated
//! motor with noisy sensors, checked against the firmware's invariants on every tick.
mod common;

use common::*;
use hopbench_firmware::{DeviceParams, Firmware};
use hopbench_protocol::{
    frame::encode_frame_vec, DeviceMessage, FaultCode, HostMessage, NackReason, Phase,
    MAX_FRAME_LEN, PROTOCOL_VERSION, TELEMETRY_BATCH_MAX,
};
use proptest::prelude::*;

#[test]
fn every_request_is_answered_with_its_seq() {
    let mut b = Bench::new();
    match b.send(HostMessage::Hello {
        protocol_version: PROTOCOL_VERSION as u16,
    }) {
        DeviceMessage::HelloAck(h) => {
            assert_eq!(h.seq, b.host_seq - 1);
            assert_eq!(h.sample_time_us, 500);
        }
        m => panic!("{m:?}"),
    }
    let r = b.send(HostMessage::Hello {
        protocol_version: 999,
    });
    assert!(matches!(
        r,
        DeviceMessage::Nack {
            reason: NackReason::VersionMismatch,
            ..
        }
    ));
    assert_eq!(
        b.send(HostMessage::Ping { nonce: 7 }),
        DeviceMessage::Pong {
            seq: b.host_seq - 1,
            nonce: 7
        }
    );
    match b.send(HostMessage::GetStatus) {
        DeviceMessage::Status(s) => {
            assert_eq!(s.phase, Phase::Idle);
            assert!(!s.configured);
            assert_eq!(s.link.frames_received, 4);
        }
        m => panic!("{m:?}"),
    }
    // Device frames carry consecutive sequence numbers.
    let seqs: Vec<u32> = b.wire.received.iter().map(|(s, _)| *s).collect();
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "{seqs:?}");
}

/// The schema fingerprint of protocol version 2, the version before this one
/// (`protocol/src/fingerprint.rs` at version 2): what an old host seeds its CRCs with.
const PREVIOUS_FINGERPRINT: u32 = 0x7460_414e;

/// The wire frame of `Hello { protocol_version: claimed }` with seq 0 as a host of
/// `version` with `fingerprint` writes it (PROTOCOL.md: version, the postcard body
/// `00` (seq 0) `00` (variant Hello) and the u16 varint, the CRC seeded with the
/// fingerprint, COBS, the delimiter).
fn hello_of_version(version: u8, fingerprint: u32, claimed: u8) -> Vec<u8> {
    assert!(claimed < 0x80, "a one-byte varint");
    let mut raw = vec![version, 0x00, 0x00, claimed];
    let mut digest = hopbench_protocol::frame::CRC.digest();
    digest.update(&fingerprint.to_le_bytes());
    digest.update(&raw);
    raw.extend_from_slice(&digest.finalize().to_le_bytes());
    // COBS, then the delimiter.
    let mut wire = vec![0u8];
    let mut code_at = 0;
    for &b in &raw {
        if b == 0 || wire.len() - code_at == 255 {
            wire[code_at] = (wire.len() - code_at) as u8;
            code_at = wire.len();
            wire.push(0);
            if b == 0 {
                continue;
            }
        }
        wire.push(b);
    }
    wire[code_at] = (wire.len() - code_at) as u8;
    wire.push(0);
    wire
}

#[test]
fn an_old_host_meeting_this_board_is_refused_naming_both_versions() {
    let old = PROTOCOL_VERSION - 1;
    // The helper writes this version's frames exactly as the protocol does.
    let hello = HostMessage::Hello {
        protocol_version: u16::from(PROTOCOL_VERSION),
    };
    assert_eq!(
        hello_of_version(
            PROTOCOL_VERSION,
            hopbench_protocol::SCHEMA_FINGERPRINT,
            PROTOCOL_VERSION
        ),
        encode_frame_vec(0, &hello).unwrap()
    );
    let mut b = Bench::new();
    let frame = hello_of_version(old, PREVIOUS_FINGERPRINT, old);
    b.fw.receive(&frame, &mut b.wire);
    b.ticks(20);
    // No HelloAck: the board does not open a session with it.
    assert!(
        !b.wire
            .received
            .iter()
            .any(|(_, m)| matches!(m, DeviceMessage::HelloAck(_))),
        "{:?}",
        b.wire.received
    );
    assert_eq!(b.fw.counters().wrong_version, 1);
    assert_eq!(b.fw.counters().frames_received, 0);
    // What the board does send names its version in every frame's first byte: the
    // old host sees frames of version PROTOCOL_VERSION only, and its session refuses
    // with both versions (`SessionError::VersionMismatch`, tested in the bench).
    let frames = b.wire.received.len();
    assert!(frames > 0, "the board's telemetry reaches the host");
    let mut bytes = Vec::new();
    let mut tx = Wire::new(1 << 16);
    for _ in 0..2 * TELEMETRY_BATCH_MAX {
        b.fw.tick(
            &mut b.plant,
            &mut EncoderView(0),
            &mut CurrentView(0.0),
            &mut tx,
        );
    }
    bytes.extend_from_slice(&tx.bytes);
    let first_frame: Vec<u8> = bytes
        .split(|&x| x == 0)
        .find(|piece| !piece.is_empty())
        .expect("a frame")
        .to_vec();
    // COBS-decode the first frame: its first byte is the version.
    let code = first_frame[0] as usize;
    assert!(code > 1, "{first_frame:?}");
    assert_eq!(first_frame[1], PROTOCOL_VERSION);
    assert_ne!(first_frame[1], old);
    // And an old-version Hello that claims this version is refused the same way: the
    // frame's version byte and CRC seed decide, not the field.
    let frame = hello_of_version(old, PREVIOUS_FINGERPRINT, PROTOCOL_VERSION);
    b.fw.receive(&frame, &mut b.wire);
    assert_eq!(b.fw.counters().wrong_version, 2);
}

#[test]
fn bad_frames_are_counted_by_cause() {
    let mut b = Bench::new();
    let mut good = encode_frame_vec(1, &HostMessage::Heartbeat).unwrap();
    let mut corrupt = good.clone();
    corrupt[2] ^= 0x55;
    b.fw.receive(&corrupt, &mut b.wire);
    b.fw.receive(&[0x01, 0x02, 0x00], &mut b.wire); // garbage
    b.fw.receive(&[0x7f; 400], &mut b.wire); // oversize run ...
    b.fw.receive(&[0x00], &mut b.wire); // ... ended by a delimiter
                                        // A CRC-valid frame whose payload is no host message.
    let undecodable = encode_frame_vec(2, &(0xffu8, 0xffu8)).unwrap();
    b.fw.receive(&undecodable, &mut b.wire);
    // Good frames, one of them after a gap in the host's seq; split mid-frame.
    let tail = good.split_off(3);
    b.fw.receive(&good, &mut b.wire);
    b.fw.receive(&tail, &mut b.wire);
    let later = encode_frame_vec(5, &HostMessage::Heartbeat).unwrap();
    b.fw.receive(&later, &mut b.wire);
    b.wire.drain();
    let c = *b.fw.counters();
    assert_eq!(c.bad_crc, 1, "{c:?}");
    assert_eq!(c.bad_cobs, 1, "garbage");
    assert_eq!(c.oversize, 1);
    assert_eq!(c.undecodable, 1);
    assert_eq!(c.frames_received, 2);
    assert_eq!(c.sequence_gaps, 3);
    assert!(b.wire.received.iter().any(|(_, m)| *m
        == DeviceMessage::Nack {
            seq: 0,
            reason: NackReason::Undecodable
        }));
}

#[test]
fn telemetry_is_decimated_batched_and_contiguous() {
    for decimation in [1u16, 3, 50] {
        let mut b = Bench::new();
        let c = hopbench_protocol::Config {
            telemetry_decimation: decimation,
            ..b.default_config()
        };
        b.configure(c);
        b.send(spin(100.0, 1000.0));
        b.ticks(1000);
        let s = b.samples();
        assert!(
            s.windows(2)
                .all(|w| w[1].index == w[0].index + decimation as u32),
            "d={decimation}"
        );
        assert!(s.iter().all(|x| x.index % decimation as u32 == 0));
        assert!(s.iter().all(|x| x.time_us == x.index as u64 * 500));
        assert!(
            s.len() as u32 >= 1000 / decimation as u32 - 1,
            "{}",
            s.len()
        );
        let batches: Vec<usize> = b
            .wire
            .received
            .iter()
            .filter_map(|(_, m)| match m {
                DeviceMessage::Telemetry(t) => Some(t.samples.len()),
                _ => None,
            })
            .collect();
        assert!(batches
            .iter()
            .all(|&n| (1..=TELEMETRY_BATCH_MAX).contains(&n)));
        assert_eq!(b.fw.counters().telemetry_dropped, 0);
    }
}

#[test]
fn events_and_samples_stay_ordered() {
    events_and_samples_stay_ordered_on(Bench::new());
}

/// The same order when the link's work is spread over ticks (the board's way).
#[test]
fn events_and_samples_stay_ordered_with_the_links_work_spread() {
    events_and_samples_stay_ordered_on(Bench::spread());
}

fn events_and_samples_stay_ordered_on(mut b: Bench) {
    // A whole profile: Idle, SpinUp, Hold, Brake, Idle, every tick sampled.
    let c = b.default_config();
    b.ticks(30);
    b.configure(c);
    b.send(spin(100.0, 2000.0));
    b.run_until(Phase::Hold, 400);
    b.ticks(100);
    b.send(HostMessage::Brake(hopbench_protocol::Brake::Ramp {
        duration_us: 100_000,
    }));
    b.run_until(Phase::Idle, 2000);
    b.ticks(30);
    // Every sample carries the phase the last phase change before it entered, and
    // the samples of each phase form one run, in the order of the changes.
    let mut phase = Phase::Idle;
    let mut runs: Vec<(Phase, usize)> = Vec::new();
    let mut next_index = 0u32;
    for (_, m) in &b.wire.received {
        match m {
            DeviceMessage::Event(e) => {
                if let hopbench_protocol::EventKind::PhaseChange { from, to } = e.kind {
                    assert_eq!(from, phase, "change at {}", e.index);
                    phase = to;
                }
            }
            DeviceMessage::Telemetry(t) => {
                for s in &t.samples {
                    assert_eq!(s.phase, phase, "sample {} out of order", s.index);
                    assert_eq!(s.index, next_index, "samples missing");
                    next_index += 1;
                    match runs.last_mut() {
                        Some((p, n)) if *p == s.phase => *n += 1,
                        _ => runs.push((s.phase, 1)),
                    }
                }
            }
            _ => {}
        }
    }
    let order: Vec<Phase> = runs.iter().map(|r| r.0).collect();
    assert_eq!(
        order,
        [
            Phase::Idle,
            Phase::SpinUp,
            Phase::Hold,
            Phase::Brake,
            Phase::Idle
        ],
        "{runs:?}"
    );
    assert!(runs.iter().all(|r| r.1 >= 10), "{runs:?}");
    // Every tick sampled; only the batch being filled is still to come.
    let unsent = b.fw.ticks() - u64::from(next_index);
    assert!(
        unsent < TELEMETRY_BATCH_MAX as u64,
        "{unsent} samples not sent"
    );
    assert_eq!(b.fw.counters().telemetry_dropped, 0);
}

#[test]
fn full_transmitter_drops_and_counts_telemetry_never_stalls() {
    let mut b = Bench::new();
    let c = b.default_config();
    b.configure(c);
    b.send(spin(100.0, 1e9));
    b.wire.capacity = 0;
    b.ticks(200);
    let dropped = b.fw.counters().telemetry_dropped;
    assert!(dropped >= 190, "{dropped}");
    assert_eq!(b.fw.phase(), Phase::Hold, "control ran on");
    b.wire.capacity = 1 << 20;
    b.ticks(400);
    // The Settled event waited and came out; telemetry resumed.
    assert!(b
        .events()
        .iter()
        .any(|e| matches!(e, hopbench_protocol::EventKind::Settled { .. })));
    assert!(b.samples().iter().any(|s| s.index >= 590));
    assert_eq!(b.fw.counters().telemetry_dropped, dropped);
}

// Sessions of valid frames against the simulated motor.
//
// The protocol's own strategies (protocol/tests/wire/strategies.rs, compiled in
// here as they are: one source for both crates' tests) give any value of every
// host message; most of those are refused, so plausible commands within the
// device's limits are mixed in, and they reach every phase.

#[path = "../../protocol/tests/wire/strategies.rs"]
#[allow(dead_code)]
mod strategies;

/// One host action: after `wait` ticks, optional line noise closed by a delimiter,
/// then `messages` as frames, cut at `cut` so that the rest arrives after the next
/// tick.
#[derive(Debug, Clone)]
struct Step {
    wait: usize,
    noise: Option<Vec<u8>>,
    messages: Vec<HostMessage>,
    cut: prop::sample::Index,
}

#[derive(Debug, Clone)]
struct Session {
    first_seq: u32,
    /// Transmit buffer, bytes: at least one frame (so no reply waits for ever), at
    /// most a few, so telemetry is dropped at times.
    capacity: usize,
    /// The host reads the buffer every this many ticks (and around each write).
    read_every: usize,
    /// Seeds the sensor noise.
    seed: u64,
    /// Peak current-sensor noise, A.
    current_noise_a: f32,
    steps: Vec<Step>,
}

fn between(lo: f32, hi: f32) -> impl Strategy<Value = f32> {
    (0.0f32..=1.0).prop_map(move |t| lo + t * (hi - lo))
}

/// Configurations a host would send: the default gains give or take 20 % (the
/// current gain at most 5 % more: past the winding's 11.36 ohm the current loop is
/// unstable, a design the host refuses), limits within the device's, and now and then
/// another period (refused).
fn plausible_config() -> impl Strategy<Value = hopbench_protocol::Config> {
    let d = DeviceParams::mkr1000_default();
    let (c, l) = (d.default_config, d.limits);
    (
        (between(0.8, 1.2), between(0.8, 1.05), between(0.8, 1.2)),
        prop_oneof![9 => Just(c.sample_time_us), 1 => any::<u32>()],
        (
            between(50.0, l.max_speed_rad_s),
            between(3.0, l.supply_voltage_v),
            between(1.0, l.max_current_a),
        ),
        1u16..=20,
        prop_oneof![1 => Just(0u32), 4 => 20u32..1000],
    )
        .prop_map(
            move |((f1, f2, fg), sample_time_us, (speed, volts, amps), dec, wd)| {
                hopbench_protocol::Config {
                    k1: c.k1 * f1,
                    k2: c.k2 * f2,
                    g: c.g * fg,
                    ki: c.ki,
                    sample_time_us,
                    max_speed_rad_s: speed,
                    max_voltage_v: volts,
                    max_current_a: amps,
                    telemetry_decimation: dec,
                    watchdog_timeout_ms: wd,
                }
            },
        )
}

fn plausible_spin_up() -> impl Strategy<Value = hopbench_protocol::SpinUp> {
    (
        between(5.0, 480.0),
        between(200.0, 20_000.0),
        between(0.5, 20.0),
        0u32..200,
    )
        .prop_map(
            |(target_rad_s, ramp_rad_s2, settle_tolerance_rad_s, hold_ms)| {
                hopbench_protocol::SpinUp {
                    target_rad_s,
                    ramp_rad_s2,
                    settle_tolerance_rad_s,
                    hold_ms,
                }
            },
        )
}

fn plausible_open_loop() -> impl Strategy<Value = hopbench_protocol::OpenLoop> {
    (between(0.5, 3.0), 1u32..400).prop_map(|(voltage_v, duration_ms)| {
        hopbench_protocol::OpenLoop {
            voltage_v,
            duration_ms,
        }
    })
}

fn plausible_brake() -> impl Strategy<Value = hopbench_protocol::Brake> {
    prop_oneof![
        (10_000u32..1_000_000)
            .prop_map(|duration_us| hopbench_protocol::Brake::Ramp { duration_us }),
        Just(hopbench_protocol::Brake::MaxEffort),
    ]
}

fn command() -> impl Strategy<Value = HostMessage> {
    prop_oneof![
        3 => plausible_config().prop_map(HostMessage::Configure),
        4 => plausible_spin_up().prop_map(HostMessage::SpinUp),
        4 => plausible_brake().prop_map(HostMessage::Brake),
        2 => Just(HostMessage::Stop),
        1 => Just(HostMessage::EmergencyStop),
        1 => Just(HostMessage::ClearFault),
        2 => plausible_open_loop().prop_map(HostMessage::OpenLoop),
        3 => Just(HostMessage::Heartbeat),
        2 => Just(HostMessage::GetStatus),
        1 => any::<u32>().prop_map(|nonce| HostMessage::Ping { nonce }),
        1 => Just(HostMessage::Hello { protocol_version: PROTOCOL_VERSION.into() }),
        2 => strategies::host_message(),
    ]
}

fn step() -> impl Strategy<Value = Step> {
    (
        prop_oneof![1 => Just(0usize), 6 => 1usize..600],
        prop::option::weighted(0.15, prop::collection::vec(any::<u8>(), 0..400)),
        prop::collection::vec(command(), 1..=3),
        any::<prop::sample::Index>(),
    )
        .prop_map(|(wait, noise, messages, cut)| Step {
            wait,
            noise,
            messages,
            cut,
        })
}

/// What a host does for one experiment: configure, spin up to a speed the
/// configuration allows, wait for Hold (with a watchdog longer than the wait)
/// and brake.
fn experiment() -> impl Strategy<Value = Vec<Step>> {
    (
        plausible_config(),
        1000u32..3000,
        (between(0.05, 0.9), between(2000.0, 20_000.0)),
        plausible_brake(),
        500usize..1500,
        any::<[prop::sample::Index; 3]>(),
    )
        .prop_map(|(config, wd, (frac, ramp), brake, wait, cuts)| {
            let config = hopbench_protocol::Config {
                sample_time_us: DeviceParams::mkr1000_default().sample_time_us,
                watchdog_timeout_ms: wd,
                ..config
            };
            let spin = hopbench_protocol::SpinUp {
                target_rad_s: frac * config.max_speed_rad_s,
                ramp_rad_s2: ramp,
                settle_tolerance_rad_s: 2.0,
                hold_ms: 0,
            };
            let steps = [
                (1, HostMessage::Configure(config)),
                (1, HostMessage::SpinUp(spin)),
                (wait, HostMessage::Brake(brake)),
            ];
            steps
                .into_iter()
                .zip(cuts)
                .map(|((wait, m), cut)| Step {
                    wait,
                    noise: None,
                    messages: vec![m],
                    cut,
                })
                .collect()
        })
}

fn session() -> impl Strategy<Value = Session> {
    let steps = prop_oneof![
        3 => step().prop_map(|s| vec![s]),
        1 => experiment(),
    ];
    (
        any::<u32>(),
        (MAX_FRAME_LEN..1024, 1usize..=40),
        any::<u64>(),
        between(0.0, 0.05),
        prop::collection::vec(steps, 1..16),
    )
        .prop_map(
            |(first_seq, (capacity, read_every), seed, current_noise_a, steps)| Session {
                first_seq,
                capacity,
                read_every,
                seed,
                current_noise_a,
                steps: steps.into_iter().flatten().collect(),
            },
        )
}

/// What a session reached.
#[derive(Debug, Default)]
struct Reached {
    phases: std::collections::BTreeSet<&'static str>,
    accepted: std::collections::BTreeSet<&'static str>,
    refused: usize,
    ticks: usize,
    /// Every fault latched at some point, one `FaultCode::bit` each.
    faults: u16,
    /// Telemetry samples the device counted as dropped.
    telemetry_dropped: u32,
}

/// The device under a session: the firmware on the simulated motor with noisy
/// sensors (the encoder off by a count now and then, the current by up to the
/// session's noise), the transmitter read by the host every few ticks and around
/// every write.
struct Flight {
    fw: Firmware,
    plant: Plant,
    wire: Wire,
    read_every: usize,
    rng: u64,
    noise_a: f32,
    reached: Reached,
    /// Tick indices at which the decimation in force called for a sample.
    sampled: Vec<u32>,
    /// Bytes the host sent that the firmware could not keep yet (the board's receive
    /// queue: handed over as [`Firmware::receive_room`] allows, before each tick).
    queued: std::collections::VecDeque<u8>,
}

impl Flight {
    fn random(&mut self) -> u64 {
        // xorshift64
        self.rng ^= self.rng << 13;
        self.rng ^= self.rng >> 7;
        self.rng ^= self.rng << 17;
        self.rng
    }

    fn receive(&mut self, bytes: &[u8]) {
        self.wire.drain();
        self.queued.extend(bytes);
        self.hand_over();
        self.wire.drain();
    }

    /// Hands the queued bytes to the firmware as far as it can keep them.
    fn hand_over(&mut self) {
        let n = self.queued.len().min(self.fw.receive_room());
        let bytes: Vec<u8> = self.queued.drain(..n).collect();
        if !bytes.is_empty() {
            self.fw.receive(&bytes, &mut self.wire);
        }
    }

    /// Whether every byte sent has been decoded.
    fn received_all(&self) -> bool {
        self.queued.is_empty()
            && self.fw.received_bytes_waiting() == 0
            && self.fw.link_decoder_idle()
    }

    /// One tick, then the invariants that hold on every tick.
    fn tick(&mut self) -> Result<(), TestCaseError> {
        let r = self.random();
        let jitter = match r % 16 {
            0 => -1,
            1 => 1,
            _ => 0,
        };
        let unit = ((r >> 8) % 2001) as f32 / 1000.0 - 1.0;
        let count = hopbench_firmware::Encoder::count(&mut self.plant);
        let mut enc = EncoderView(count.wrapping_add(jitter));
        let mut cur = CurrentView(self.plant.current as f32 + unit * self.noise_a);
        self.hand_over();
        let tick = self.fw.ticks();
        self.fw
            .tick(&mut self.plant, &mut enc, &mut cur, &mut self.wire);
        // The decimation in force for this tick's sample: a Configure decoded at the
        // tick's start (the link's work spread) set it.
        let decimation = u64::from(self.fw.config().telemetry_decimation.max(1));
        if tick % decimation == 0 {
            self.sampled.push(tick as u32);
        }
        let phase = self.fw.phase();
        let volts = self.plant.volts;
        let limit = self.fw.config().max_voltage_v as f64;
        prop_assert!(volts.is_finite(), "{volts} V");
        prop_assert!(
            volts.abs() <= limit,
            "{volts} V over {limit} V in {phase:?}"
        );
        prop_assert!(volts.abs() <= self.fw.params().limits.supply_voltage_v as f64);
        if matches!(phase, Phase::Idle | Phase::Fault) {
            prop_assert!(
                !self.plant.enabled && volts == 0.0,
                "bridge on in {phase:?}: {volts} V"
            );
        }
        // A fault stays latched exactly as long as the phase is Fault.
        prop_assert_eq!(
            self.fw.latched_faults() != 0,
            phase == Phase::Fault,
            "latched {:#x} in {:?}",
            self.fw.latched_faults(),
            phase
        );
        self.reached.phases.insert(phase.name());
        self.reached.faults |= self.fw.latched_faults();
        self.reached.ticks += 1;
        self.plant.advance();
        if self.reached.ticks % self.read_every == 0 {
            self.wire.drain();
        }
        Ok(())
    }
}

fn reply_fits(request: &HostMessage, reply: &DeviceMessage) -> bool {
    let version = u16::from(PROTOCOL_VERSION);
    match (request, reply) {
        (HostMessage::Ping { nonce }, DeviceMessage::Pong { nonce: n, .. }) => n == nonce,
        (HostMessage::Hello { protocol_version }, DeviceMessage::HelloAck(h)) => {
            *protocol_version == version && h.protocol_version == version
        }
        (
            HostMessage::Hello { protocol_version },
            DeviceMessage::Nack {
                reason: NackReason::VersionMismatch,
                ..
            },
        ) => *protocol_version != version,
        (HostMessage::GetStatus, DeviceMessage::Status(_)) => true,
        (HostMessage::Ping { .. } | HostMessage::Hello { .. } | HostMessage::GetStatus, _) => false,
        (_, DeviceMessage::Ack { .. } | DeviceMessage::Nack { .. }) => true,
        _ => false,
    }
}

fn name(m: &HostMessage) -> &'static str {
    match m {
        HostMessage::Hello { .. } => "Hello",
        HostMessage::Ping { .. } => "Ping",
        HostMessage::Configure(_) => "Configure",
        HostMessage::SpinUp(_) => "SpinUp",
        HostMessage::Brake(hopbench_protocol::Brake::Ramp { .. }) => "Brake(Ramp)",
        HostMessage::Brake(hopbench_protocol::Brake::MaxEffort) => "Brake(MaxEffort)",
        HostMessage::Stop => "Stop",
        HostMessage::EmergencyStop => "EmergencyStop",
        HostMessage::Heartbeat => "Heartbeat",
        HostMessage::GetStatus => "GetStatus",
        HostMessage::ClearFault => "ClearFault",
        HostMessage::OpenLoop(_) => "OpenLoop",
    }
}

/// Flies `session`, checking the invariants on every tick and, at the end, that
/// every request got exactly one reply of its kind, matched by its seq, that no
/// telemetry went missing uncounted and that the flywheel never turned backwards.
fn fly(session: &Session, spread: bool) -> Result<Reached, TestCaseError> {
    let params = DeviceParams::mkr1000_default();
    let mut fw = Firmware::new(params.clone());
    fw.spread_link_work(spread);
    let mut f = Flight {
        fw,
        plant: Plant::new(&params),
        wire: Wire::new(session.capacity),
        read_every: session.read_every,
        rng: session.seed | 1,
        noise_a: session.current_noise_a,
        reached: Reached::default(),
        sampled: Vec::new(),
        queued: Default::default(),
    };
    let mut seq = session.first_seq;
    let mut sent: Vec<(u32, HostMessage)> = Vec::new();
    let mut rest: Vec<u8> = Vec::new();
    for step in &session.steps {
        for _ in 0..step.wait {
            f.tick()?;
            if !rest.is_empty() {
                let bytes = std::mem::take(&mut rest);
                f.receive(&bytes);
            }
        }
        let mut bytes = std::mem::take(&mut rest);
        if let Some(noise) = &step.noise {
            bytes.extend_from_slice(noise);
            bytes.push(0);
        }
        for m in &step.messages {
            bytes.extend(encode_frame_vec(seq, m).unwrap());
            sent.push((seq, m.clone()));
            seq = seq.wrapping_add(1);
        }
        let cut = step.cut.index(bytes.len() + 1);
        rest = bytes.split_off(cut);
        f.receive(&bytes);
    }
    f.tick()?;
    f.receive(&rest);
    // Until every byte is decoded (the link's work spread: a share a tick), then long
    // enough for anything still queued to go out.
    while !f.received_all() {
        f.tick()?;
    }
    for _ in 0..100 {
        f.tick()?;
    }
    f.wire.drain();

    // Every valid frame reached the dispatcher once; nothing else did.
    let counters = *f.fw.counters();
    prop_assert_eq!(counters.frames_received as usize, sent.len());
    prop_assert_eq!(counters.undecodable, 0);
    prop_assert_eq!(f.fw.messages_dropped(), 0);
    let mut replies: std::collections::HashMap<u32, Vec<&DeviceMessage>> = Default::default();
    for (_, m) in &f.wire.received {
        if let Some(s) = reply_seq(m) {
            replies.entry(s).or_default().push(m);
        }
    }
    for (s, request) in &sent {
        let got = replies.remove(s).unwrap_or_default();
        prop_assert_eq!(
            got.len(),
            1,
            "seq {}: {:?} answered by {:?}",
            s,
            request,
            got
        );
        prop_assert!(
            reply_fits(request, got[0]),
            "{:?} answered by {:?}",
            request,
            got[0]
        );
        match got[0] {
            DeviceMessage::Nack { .. } => f.reached.refused += 1,
            _ => {
                f.reached.accepted.insert(name(request));
            }
        }
    }
    prop_assert!(replies.is_empty(), "replies to nothing sent: {:?}", replies);
    // Device frames are numbered consecutively from 0.
    for (i, (s, _)) in f.wire.received.iter().enumerate() {
        prop_assert_eq!(*s, i as u32);
    }
    prop_assert_eq!(counters.frames_sent as usize, f.wire.received.len());
    f.reached.telemetry_dropped = counters.telemetry_dropped;
    // Telemetry: in order, only where the decimation called for a sample, and
    // every sample either sent, counted as dropped, or in the batch being filled.
    let sent_samples: Vec<u32> = f
        .wire
        .received
        .iter()
        .filter_map(|(_, m)| match m {
            DeviceMessage::Telemetry(t) => Some(t.samples.iter().map(|s| s.index)),
            _ => None,
        })
        .flatten()
        .collect();
    prop_assert!(sent_samples.windows(2).all(|w| w[0] < w[1]));
    let due: std::collections::BTreeSet<u32> = f.sampled.iter().copied().collect();
    prop_assert!(sent_samples.iter().all(|i| due.contains(i)));
    let unaccounted =
        f.sampled.len() as i64 - sent_samples.len() as i64 - i64::from(counters.telemetry_dropped);
    prop_assert!(
        (0..TELEMETRY_BATCH_MAX as i64).contains(&unaccounted),
        "{} samples due, {} sent, {} counted as dropped",
        f.sampled.len(),
        sent_samples.len(),
        counters.telemetry_dropped
    );
    // Braking never turns the flywheel backwards by more than the estimator can see
    // (one count over its window).
    let resolution = f64::from(f.fw.speed_resolution_rad_s());
    prop_assert!(
        f.plant.min_omega > -resolution,
        "reversed to {} rad/s",
        f.plant.min_omega
    );
    Ok(f.reached)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    /// Valid frames (with line noise between some) and plausible sensor values:
    /// the bridge is off in Idle and Fault, the voltage within the configured limit
    /// on every tick, every request answered once, and nothing panics.
    #[test]
    fn sessions_of_valid_frames_keep_the_firmware_invariants(session in session()) {
        fly(&session, false)?;
    }

    /// The same invariants (every request answered once, by its seq; no sample lost
    /// uncounted; consecutive device sequence numbers) with the link's work spread
    /// over ticks, as the board runs it.
    #[test]
    fn sessions_keep_the_invariants_with_the_links_work_spread(session in session()) {
        fly(&session, true)?;
    }
}

/// The sessions the property test draws reach every phase and get every command
/// accepted, so its invariants are checked where they matter.
#[test]
fn the_sessions_reach_every_phase_and_every_command() {
    use proptest::strategy::ValueTree;
    use proptest::test_runner::TestRunner;
    let mut runner = TestRunner::deterministic();
    let strategy = session();
    let mut all = Reached::default();
    let mut braked = 0;
    let mut dropping = 0;
    for _ in 0..48 {
        let s = strategy.new_tree(&mut runner).unwrap().current();
        let r = fly(&s, false).unwrap_or_else(|e| panic!("{e}: {s:?}"));
        if r.accepted.iter().any(|a| a.starts_with("Brake")) {
            braked += 1;
        }
        all.phases.extend(r.phases);
        all.accepted.extend(r.accepted);
        all.refused += r.refused;
        all.faults |= r.faults;
        if r.telemetry_dropped > 0 {
            dropping += 1;
        }
        all.ticks += r.ticks;
    }
    for p in Phase::ALL {
        assert!(
            all.phases.contains(p.name()),
            "{p:?} never reached: {all:?}"
        );
    }
    // Trips of the checks themselves, not only emergency stops.
    assert!(
        all.faults & !FaultCode::EmergencyStop.bit() != 0,
        "no safety trip: {all:?}"
    );
    for m in [
        "Hello",
        "Ping",
        "Configure",
        "SpinUp",
        "Brake(Ramp)",
        "Brake(MaxEffort)",
        "Stop",
        "EmergencyStop",
        "Heartbeat",
        "GetStatus",
        "ClearFault",
        "OpenLoop",
    ] {
        assert!(all.accepted.contains(m), "{m} never accepted: {all:?}");
    }
    assert!(all.refused > 0);
    assert!(braked >= 16, "{braked} of 48 sessions braked");
    assert!(dropping >= 8, "{dropping} of 48 sessions dropped telemetry");
}

/// Answers to the requests `from..from + n` in `received`, by the request's seq.
fn answers(received: &[(u32, DeviceMessage)], from: u32, n: u32) -> Vec<Vec<DeviceMessage>> {
    (from..from + n)
        .map(|seq| {
            received
                .iter()
                .map(|(_, m)| m)
                .filter(|m| reply_seq(m) == Some(seq))
                .cloned()
                .collect()
        })
        .collect()
}

/// More requests in flight than replies may wait: with the transmitter full, the
/// first `REPLIES_WAITING_MAX` are carried out and answered once it drains, the rest
/// are refused with `Nack(Busy)`, counted, and every request gets exactly one answer.
#[test]
fn requests_beyond_the_waiting_bound_are_refused_busy_and_each_is_answered_once() {
    use hopbench_firmware::link::REPLIES_WAITING_MAX;
    let mut b = Bench::new();
    let extra = 7u32;
    let n = REPLIES_WAITING_MAX as u32 + extra;
    let from = b.host_seq;
    let mut burst = Vec::new();
    for k in 0..n {
        burst.extend(encode_frame_vec(from + k, &HostMessage::Ping { nonce: k }).unwrap());
    }
    // Nothing fits the transmitter while the burst arrives.
    b.wire.capacity = 0;
    b.fw.receive(&burst, &mut b.wire);
    assert_eq!(b.fw.requests_refused(), extra);
    assert_eq!(b.fw.messages_dropped(), 0);
    assert_eq!(b.fw.counters().frames_received, n);
    b.wire.capacity = 1 << 20;
    b.tick();
    let got = answers(&b.wire.received, from, n);
    for (k, a) in got.iter().enumerate() {
        let seq = from + k as u32;
        let want = if (k as u32) < REPLIES_WAITING_MAX as u32 {
            DeviceMessage::Pong {
                seq,
                nonce: k as u32,
            }
        } else {
            DeviceMessage::Nack {
                seq,
                reason: NackReason::Busy,
            }
        };
        assert_eq!(a, &vec![want], "request {k}");
    }
    // Room again: the next request is carried out.
    assert_eq!(
        b.send(HostMessage::Ping { nonce: 99 }),
        DeviceMessage::Pong {
            seq: b.host_seq - 1,
            nonce: 99
        }
    );
}

/// A refused request is not carried out (a SpinUp stays Idle), an EmergencyStop in
/// the same burst is (and is answered with its Ack, not a Nack), and with room in the
/// transmitter a burst of any length is answered in full.
#[test]
fn a_refused_request_is_not_carried_out_but_an_emergency_stop_always_is() {
    use hopbench_firmware::link::REPLIES_WAITING_MAX;
    let mut b = Bench::new();
    b.configure(b.default_config());
    let from = b.host_seq;
    let mut burst = Vec::new();
    for k in 0..REPLIES_WAITING_MAX as u32 {
        burst.extend(encode_frame_vec(from + k, &HostMessage::Heartbeat).unwrap());
    }
    let spin_seq = from + REPLIES_WAITING_MAX as u32;
    burst.extend(encode_frame_vec(spin_seq, &spin(100.0, 1000.0)).unwrap());
    burst.extend(encode_frame_vec(spin_seq + 1, &HostMessage::EmergencyStop).unwrap());
    burst.extend(encode_frame_vec(spin_seq + 2, &HostMessage::GetStatus).unwrap());
    b.wire.capacity = 0;
    b.fw.receive(&burst, &mut b.wire);
    assert_eq!(
        b.fw.phase(),
        Phase::Fault,
        "the emergency stop acted at once"
    );
    b.wire.capacity = 1 << 20;
    b.tick();
    let got = answers(&b.wire.received, spin_seq, 3);
    let busy = |seq| DeviceMessage::Nack {
        seq,
        reason: NackReason::Busy,
    };
    assert_eq!(got[0], vec![busy(spin_seq)]);
    assert_eq!(got[1], vec![DeviceMessage::Ack { seq: spin_seq + 1 }]);
    assert_eq!(got[2], vec![busy(spin_seq + 2)]);
    assert_eq!(b.fw.requests_refused(), 2);

    // A transmitter with room answers a burst four times the bound, every one.
    let mut b = Bench::new();
    let n = 4 * REPLIES_WAITING_MAX as u32;
    let from = b.host_seq;
    let mut burst = Vec::new();
    for k in 0..n {
        burst.extend(encode_frame_vec(from + k, &HostMessage::Ping { nonce: k }).unwrap());
    }
    b.fw.receive(&burst, &mut b.wire);
    b.wire.drain();
    let got = answers(&b.wire.received, from, n);
    assert!(
        got.iter()
            .enumerate()
            .all(|(k, a)| matches!(a.as_slice(), [DeviceMessage::Pong { nonce, .. }] if *nonce == k as u32)),
        "{got:?}"
    );
    assert_eq!(b.fw.requests_refused(), 0);
}

/// Frames other than telemetry in `received`.
fn non_telemetry(received: &[(u32, DeviceMessage)]) -> Vec<DeviceMessage> {
    received
        .iter()
        .map(|(_, m)| m.clone())
        .filter(|m| !matches!(m, DeviceMessage::Telemetry(_)))
        .collect()
}

/// With the link's work spread, `receive` only keeps a burst of requests: the ticks
/// decode it, [`RX_WORK_PER_TICK`] bytes of work each, carry each request out as the
/// first stage of the tick after the one that checked it, and answer from the tick
/// after that, one reply a tick, in the requests' order, each once; no frame goes out
/// from `receive` itself.
#[test]
fn spread_link_work_answers_one_request_a_tick_in_order() {
    let mut b = Bench::spread();
    b.ticks(3);
    let from = b.host_seq;
    let n = 5u32;
    let mut burst = Vec::new();
    for k in 0..n {
        burst.extend(encode_frame_vec(from + k, &HostMessage::Ping { nonce: k }).unwrap());
    }
    let before = b.wire.received.len();
    let decoded_before = b.fw.counters().frames_received;
    b.fw.receive(&burst, &mut b.wire);
    b.wire.drain();
    assert_eq!(b.wire.received.len(), before, "sent from receive");
    assert_eq!(
        b.fw.counters().frames_received,
        decoded_before,
        "decoded in receive"
    );
    assert_eq!(b.fw.received_bytes_waiting(), burst.len());
    // The tick that checks the first request does not carry it out (it is the next
    // tick's first stage), and the tick that carries it out sends none of the replies.
    b.tick();
    assert_eq!(
        b.fw.counters().frames_received,
        decoded_before,
        "carried out in the tick that checked it"
    );
    assert!(!b.fw.link_decoder_idle(), "no checked request waits");
    b.tick();
    assert_eq!(b.fw.counters().frames_received, decoded_before + 1);
    assert!(non_telemetry(&b.wire.received[before..]).is_empty());
    let mut replies = Vec::new();
    for _ in 0..40 {
        let seen = b.wire.received.len();
        b.tick();
        let sent = non_telemetry(&b.wire.received[seen..]);
        assert!(sent.len() <= 1, "two frames in a tick: {sent:?}");
        replies.extend(sent);
    }
    let want: Vec<DeviceMessage> = (0..n)
        .map(|k| DeviceMessage::Pong {
            seq: from + k,
            nonce: k,
        })
        .collect();
    assert_eq!(replies, want);
    assert_eq!(b.fw.received_bytes_waiting(), 0);
    // Device frames still carry consecutive sequence numbers.
    let seqs: Vec<u32> = b.wire.received.iter().map(|(s, _)| *s).collect();
    assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "{seqs:?}");
    assert_eq!(b.fw.counters().telemetry_dropped, 0);
}

/// A long request's decoding takes several ticks (its bytes, its COBS step and
/// checks, its message: each a stage of about its length), a short one's one; bytes
/// beyond what the firmware can keep are refused by `receive_room` and, handed anyway,
/// dropped and counted.
#[test]
fn spread_link_work_decodes_a_long_request_over_ticks_and_bounds_what_it_keeps() {
    use hopbench_firmware::link::{RX_BUFFER_LEN, RX_WORK_PER_TICK};
    let mut b = Bench::spread();
    b.ticks(2);
    let config = encode_frame_vec(b.host_seq, &HostMessage::Configure(b.default_config()));
    let config = config.unwrap();
    assert!(2 * config.len() > RX_WORK_PER_TICK, "a short Configure");
    b.host_seq += 1;
    b.fw.receive(&config, &mut b.wire);
    let ticks = b.tick_until_configured(10);
    assert!(
        ticks >= 2,
        "a {} B Configure decoded in {ticks} tick",
        config.len()
    );
    let ping = encode_frame_vec(b.host_seq, &HostMessage::Ping { nonce: 7 }).unwrap();
    b.host_seq += 1;
    let decoded = b.fw.counters().frames_received;
    b.fw.receive(&ping, &mut b.wire);
    // Collected and checked in one tick, carried out as the next one's first stage.
    b.tick();
    assert_eq!(
        b.fw.counters().frames_received,
        decoded,
        "a Ping carried out in the tick that checked it"
    );
    b.tick();
    assert_eq!(
        b.fw.counters().frames_received,
        decoded + 1,
        "a Ping over two ticks"
    );

    assert_eq!(b.fw.receive_room(), RX_BUFFER_LEN);
    let noise = vec![0x55u8; RX_BUFFER_LEN + 10];
    b.fw.receive(&noise, &mut b.wire);
    assert_eq!(b.fw.receive_room(), 0);
    assert_eq!(b.fw.received_bytes_dropped(), 10);
    assert_eq!(b.fw.received_bytes_waiting(), RX_BUFFER_LEN);
    // The oversize run is decoded away, a share a tick, and counted once ended.
    for _ in 0..RX_BUFFER_LEN / RX_WORK_PER_TICK {
        b.tick();
    }
    assert_eq!(b.fw.received_bytes_waiting(), 0);
    assert_eq!(b.fw.receive_room(), RX_BUFFER_LEN);
    b.fw.receive(&[0], &mut b.wire);
    b.tick();
    assert_eq!(b.fw.counters().oversize, 1);
    let r = b.send(HostMessage::Ping { nonce: 9 });
    assert!(matches!(r, DeviceMessage::Pong { nonce: 9, .. }), "{r:?}");
}

/// With the link's work spread, replies that cannot go out pile up, so the
/// `Nack(Busy)` bound is reached: the requests beyond it are refused, not carried
/// out, and every request still gets exactly one answer, in order.
#[test]
fn spread_link_work_refuses_beyond_the_waiting_bound_and_answers_each_once() {
    use hopbench_firmware::link::REPLIES_WAITING_MAX;
    let mut b = Bench::spread();
    b.configure(b.default_config());
    let from = b.host_seq;
    let mut burst = Vec::new();
    for k in 0..REPLIES_WAITING_MAX as u32 {
        burst.extend(encode_frame_vec(from + k, &HostMessage::Ping { nonce: k }).unwrap());
    }
    let spin_seq = from + REPLIES_WAITING_MAX as u32;
    burst.extend(encode_frame_vec(spin_seq, &spin(100.0, 1000.0)).unwrap());
    burst.extend(encode_frame_vec(spin_seq + 1, &HostMessage::GetStatus).unwrap());
    // The transmitter takes nothing while the burst is decoded.
    b.wire.capacity = 0;
    b.fw.receive(&burst, &mut b.wire);
    for _ in 0..200 {
        if b.fw.received_bytes_waiting() == 0 && b.fw.link_decoder_idle() {
            break;
        }
        b.tick();
    }
    assert_eq!(b.fw.received_bytes_waiting(), 0);
    assert_eq!(b.fw.requests_refused(), 2);
    assert_eq!(
        b.fw.phase(),
        Phase::Idle,
        "a refused SpinUp was carried out"
    );
    b.wire.capacity = 1 << 20;
    b.ticks(2 * REPLIES_WAITING_MAX + 10);
    let n = REPLIES_WAITING_MAX as u32 + 2;
    let got = answers(&b.wire.received, from, n);
    for (k, a) in got.iter().enumerate() {
        let seq = from + k as u32;
        let want = if (k as u32) < REPLIES_WAITING_MAX as u32 {
            DeviceMessage::Pong {
                seq,
                nonce: k as u32,
            }
        } else {
            DeviceMessage::Nack {
                seq,
                reason: NackReason::Busy,
            }
        };
        assert_eq!(a, &vec![want], "request {k}");
    }
    // In the requests' order.
    let order: Vec<u32> = b
        .wire
        .received
        .iter()
        .filter_map(|(_, m)| reply_seq(m))
        .filter(|s| (from..from + n).contains(s))
        .collect();
    assert_eq!(order, (from..from + n).collect::<Vec<_>>());
    assert_eq!(b.fw.messages_dropped(), 0);
}

/// With the link's work spread, the tick that carries out a Configure decodes nothing
/// more (its checks and precomputed terms cost about a tick's share of decoding): the
/// request behind it waits whole for the next tick, and both are answered in order.
#[test]
fn spread_link_work_decodes_nothing_more_on_a_configures_tick() {
    let mut b = Bench::spread();
    let seq = b.host_seq;
    let mut bytes = encode_frame_vec(seq, &HostMessage::Configure(b.default_config())).unwrap();
    let ping = encode_frame_vec(seq + 1, &HostMessage::Ping { nonce: 7 }).unwrap();
    bytes.extend(&ping);
    b.host_seq = seq + 2;
    b.fw.receive(&bytes, &mut b.wire);
    b.tick_until_configured(20);
    assert_eq!(
        b.fw.received_bytes_waiting(),
        ping.len(),
        "the Ping's bytes were decoded on the Configure's tick"
    );
    assert!(b.fw.link_decoder_idle());
    b.ticks(10);
    let answered = answers(&b.wire.received, seq, 2);
    assert_eq!(answered[0], vec![DeviceMessage::Ack { seq }]);
    assert_eq!(
        answered[1],
        vec![DeviceMessage::Pong {
            seq: seq + 1,
            nonce: 7
        }]
    );
}

/// With the link's work spread, the tick that completes a reply encoded over two
/// ticks (a HelloAck) decodes at most half a tick's share of the bytes behind it.
#[test]
fn spread_link_work_decodes_half_as_much_on_the_tick_completing_a_staged_reply() {
    use hopbench_firmware::link::RX_WORK_PER_TICK;
    let acks = |b: &Bench| {
        b.wire
            .received
            .iter()
            .filter(|(_, m)| matches!(m, DeviceMessage::HelloAck(_)))
            .count()
    };
    let mut b = Bench::spread();
    let hello = HostMessage::Hello {
        protocol_version: u16::from(PROTOCOL_VERSION),
    };
    b.fw.receive(&encode_frame_vec(b.host_seq, &hello).unwrap(), &mut b.wire);
    // Collected and checked on the first tick, carried out on the next.
    b.ticks(2);
    assert_eq!(acks(&b), 0);
    // A long frame behind it, collected over ticks: noise ending in a delimiter.
    let mut noise = vec![0x5a; 4 * RX_WORK_PER_TICK];
    noise.push(0);
    b.fw.receive(&noise, &mut b.wire);
    let errors = |b: &Bench| {
        let c = b.fw.counters();
        c.bad_crc + c.bad_cobs + c.oversize + c.undecodable + c.wrong_version
    };
    let before = errors(&b);
    let mut ticks = 0;
    loop {
        let waiting = b.fw.received_bytes_waiting();
        let sent = acks(&b);
        b.tick();
        ticks += 1;
        let decoded = waiting - b.fw.received_bytes_waiting();
        if acks(&b) > sent {
            assert!(decoded > 0, "nothing decoded");
            assert!(decoded <= RX_WORK_PER_TICK / 2, "{decoded} bytes decoded");
            break;
        }
        assert_eq!(decoded, RX_WORK_PER_TICK, "a tick's share on tick {ticks}");
        assert!(ticks < 20, "no HelloAck after {ticks} ticks");
    }
    b.ticks(10);
    assert_eq!(b.fw.received_bytes_waiting(), 0);
    assert_eq!(errors(&b), before + 1, "the noise is one bad frame");
}

/// With the link's work spread, an EmergencyStop takes the outputs off at the next
/// tick (the tick that runs after its bytes arrived) when no other request's bytes
/// wait before it (unlike other requests, it does not wait for the next tick once
/// checked), and behind a burst as soon as the ticks' decoding reaches it (a tick per
/// [`RX_WORK_PER_TICK`] bytes of the stages before it, or per request before it,
/// whichever is more); its Ack and Fault event follow on later ticks, in that order.
#[test]
fn spread_link_work_stops_at_the_next_tick_alone_and_within_the_decode_bound_behind_a_burst() {
    use hopbench_firmware::link::RX_WORK_PER_TICK;
    let mut b = Bench::spread();
    b.configure(b.default_config());
    b.send(spin(100.0, 2000.0));
    b.run_until(Phase::Hold, 400);
    assert!(b.plant.enabled);
    let stop = encode_frame_vec(b.host_seq, &HostMessage::EmergencyStop).unwrap();
    b.host_seq += 1;
    b.fw.receive(&stop, &mut b.wire);
    b.tick();
    assert_eq!(b.fw.phase(), Phase::Fault);
    assert!(
        !b.plant.enabled && b.plant.volts == 0.0,
        "{} V",
        b.plant.volts
    );

    let mut b = Bench::spread();
    b.configure(b.default_config());
    b.send(spin(100.0, 2000.0));
    b.run_until(Phase::Hold, 400);
    let from = b.host_seq;
    let mut burst = Vec::new();
    for k in 0..4u32 {
        burst.extend(encode_frame_vec(from + k, &HostMessage::Ping { nonce: k }).unwrap());
    }
    let ahead = burst.len();
    let stop_seq = from + 4;
    burst.extend(encode_frame_vec(stop_seq, &HostMessage::EmergencyStop).unwrap());
    b.host_seq = stop_seq + 1;
    // Three stages of about a frame's length each, for the frames ahead and its own,
    // and a tick for each request ahead (a request is carried out only as its
    // tick's first stage; the EmergencyStop as soon as it is checked).
    let bound = ((3 * burst.len()).div_ceil(RX_WORK_PER_TICK) + 1).max(4 + 1);
    assert!(3 * ahead > RX_WORK_PER_TICK, "nothing waits");
    let before = b.wire.received.len();
    b.fw.receive(&burst, &mut b.wire);
    let mut ticks = 0;
    while b.plant.enabled {
        b.tick();
        ticks += 1;
        assert!(ticks <= bound, "outputs on {ticks} ticks after the burst");
    }
    assert!(ticks > 1, "the requests ahead were decoded in one tick");
    assert_eq!(b.fw.phase(), Phase::Fault);
    assert_eq!(b.plant.volts, 0.0);
    b.ticks(20);
    let after: Vec<DeviceMessage> = non_telemetry(&b.wire.received[before..]);
    let ack = after
        .iter()
        .position(|m| *m == DeviceMessage::Ack { seq: stop_seq })
        .expect("the EmergencyStop's Ack");
    let fault = after
        .iter()
        .position(|m| {
            matches!(m, DeviceMessage::Event(e) if matches!(e.kind, hopbench_protocol::EventKind::Fault { code: FaultCode::EmergencyStop, .. }))
        })
        .expect("its Fault event");
    assert!(ack < fault, "{after:?}");
    assert_eq!(
        answers(&b.wire.received, from, 5)
            .iter()
            .filter(|a| a.len() == 1)
            .count(),
        5
    );
}

/// A request with events (a SpinUp, and later the Brake) closes the open batch before
/// its events, at the next tick when the link's work is spread; the samples stay in
/// order around each event, every tick's sample once and none dropped, the ones
/// before the event's tick before it and the rest after. Spread, the sample of the
/// request's tick goes into the next batch at the closing tick and the closing tick's
/// own a tick later (so that tick encodes one sample besides the close); in both
/// link modes.
#[test]
fn samples_stay_in_order_around_the_events_of_a_request_in_both_link_modes() {
    for spread in [false, true] {
        let mut b = if spread {
            Bench::spread()
        } else {
            Bench::new()
        };
        let config = hopbench_protocol::Config {
            telemetry_decimation: 1,
            ..b.default_config()
        };
        b.configure(config);
        b.ticks(5);
        let before = b.wire.received.len();
        let r = b.send(spin(100.0, 2000.0));
        assert!(matches!(r, DeviceMessage::Ack { .. }), "{r:?}");
        b.run_until(Phase::Hold, 400);
        let r = b.send(HostMessage::Brake(hopbench_protocol::Brake::MaxEffort));
        assert!(matches!(r, DeviceMessage::Ack { .. }), "{r:?}");
        b.ticks(3 * TELEMETRY_BATCH_MAX);
        // Samples and phase changes in the order they went out.
        let mut samples = Vec::new();
        let mut changes = Vec::new();
        for (_, m) in &b.wire.received[before..] {
            match m {
                DeviceMessage::Telemetry(batch) => samples.extend(batch.samples.iter().copied()),
                DeviceMessage::Event(e) => {
                    if let hopbench_protocol::EventKind::PhaseChange { to, .. } = e.kind {
                        changes.push((samples.len(), e.index, to));
                    }
                }
                _ => {}
            }
        }
        assert!(
            samples.windows(2).all(|w| w[1].index == w[0].index + 1),
            "spread {spread}: indices {:?}",
            samples.iter().map(|s| s.index).collect::<Vec<_>>()
        );
        let tos: Vec<Phase> = changes.iter().map(|c| c.2).collect();
        assert_eq!(
            tos,
            [Phase::SpinUp, Phase::Hold, Phase::Brake],
            "spread {spread}"
        );
        for &(at, index, to) in &changes {
            assert!(
                at > 0 && at < samples.len(),
                "spread {spread}: {to:?} at {at}"
            );
            assert!(samples[at - 1].index < index, "spread {spread}: {to:?}");
            assert_eq!(samples[at].index, index, "spread {spread}: {to:?}");
            assert_eq!(samples[at].phase, to, "spread {spread}");
        }
        assert_eq!(b.fw.counters().telemetry_dropped, 0, "spread {spread}");
    }
}

/// With the link's work spread, a long reply (a Status, a HelloAck) is encoded over
/// two ticks: the first sends no frame, the second sends it whole, as the bytes of its
/// message; telemetry batches closed meanwhile go after it, with consecutive sequence
/// numbers, none dropped. Unspread, it goes out from `receive`.
#[test]
fn a_long_reply_goes_out_over_two_ticks_when_the_link_work_is_spread() {
    for spread in [false, true] {
        let mut b = if spread {
            Bench::spread()
        } else {
            Bench::new()
        };
        b.configure(b.default_config());
        b.ticks(3);
        let seq = b.host_seq;
        b.host_seq += 1;
        let frame = encode_frame_vec(seq, &HostMessage::GetStatus).unwrap();
        let before = b.wire.received.len();
        b.fw.receive(&frame, &mut b.wire);
        b.wire.drain();
        let replies = |b: &Bench| {
            b.wire.received[before..]
                .iter()
                .filter(|(_, m)| reply_seq(m) == Some(seq))
                .count()
        };
        if !spread {
            assert_eq!(replies(&b), 1, "unspread: from receive");
            continue;
        }
        // Checked, carried out, then half encoded: no reply for three ticks.
        for k in 0..3 {
            b.tick();
            assert_eq!(replies(&b), 0, "a reply at tick {k}");
        }
        b.tick();
        assert_eq!(replies(&b), 1, "no reply at the fourth tick");
        let status = b.wire.received[before..]
            .iter()
            .find(|(_, m)| reply_seq(m) == Some(seq))
            .map(|(_, m)| m.clone());
        assert!(
            matches!(status, Some(DeviceMessage::Status(ref s)) if s.seq == seq && s.configured),
            "{status:?}"
        );
        // Many Status replies while batches close: consecutive device sequence numbers.
        for _ in 0..12 {
            let f = encode_frame_vec(b.host_seq, &HostMessage::GetStatus).unwrap();
            b.host_seq += 1;
            b.fw.receive(&f, &mut b.wire);
            b.ticks(3);
        }
        b.ticks(40);
        let seqs: Vec<u32> = b.wire.received.iter().map(|(s, _)| *s).collect();
        assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "{seqs:?}");
        let statuses = b
            .wire
            .received
            .iter()
            .filter(|(_, m)| matches!(m, DeviceMessage::Status(_)))
            .count();
        assert_eq!(statuses, 13);
        assert_eq!(b.fw.counters().telemetry_dropped, 0);
        assert_eq!(b.fw.counters().bad_crc, 0);
    }
}
