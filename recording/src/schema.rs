//! The recording format: MCAP channels, their JSON messages and metadata names.
//!
//! This module is the single definition of what a hopbench recording holds; the
//! recorder writes these types and replay, identification and campaigns read them.
//! `recordings/README.md` documents the same for Foxglove and Python users.
//!
//! Every channel uses message encoding `json` with a `jsonschema` schema, so the
//! Foxglove app plots the fields and the Python `mcap` package reads them with
//! nothing else installed. Log times are device time (µs) on a host-aligned epoch:
//! `log_time_ns = epoch_ns + time_us * 1000`, where `epoch_ns` is the host's
//! wall-clock time (ns since the Unix epoch) at the handshake minus the device time
//! then; it is stored in the `/experiment` start message.

use serde::{Deserialize, Serialize};

/// Topic of the per-sample telemetry channel ([`TelemetryRecord`]).
pub const TOPIC_TELEMETRY: &str = "/telemetry";
/// Topic of the event channel ([`EventRecord`]).
pub const TOPIC_EVENTS: &str = "/events";
/// Topic of the experiment channel ([`ExperimentRecord`]: start, then end).
pub const TOPIC_EXPERIMENT: &str = "/experiment";
/// Topic of the link-counter channel ([`LinkRecord`]).
pub const TOPIC_LINK: &str = "/link";

/// Name of the metadata record holding [`RunMetadata`] as string pairs.
pub const METADATA_RUN: &str = "hopbench.run";
/// Name of the metadata record holding the robot file (key `toml`) used.
pub const METADATA_ROBOT: &str = "hopbench.robot";

/// Schema names, one per channel, as stored in the MCAP Schema records.
pub const SCHEMA_TELEMETRY: &str = "hopbench.Telemetry";
/// Schema name of `/events`.
pub const SCHEMA_EVENT: &str = "hopbench.Event";
/// Schema name of `/experiment`.
pub const SCHEMA_EXPERIMENT: &str = "hopbench.Experiment";
/// Schema name of `/link`.
pub const SCHEMA_LINK: &str = "hopbench.Link";

/// One telemetry sample on `/telemetry`, as the device sent it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TelemetryRecord {
    /// Device tick index; consecutive samples differ by the decimation.
    pub index: u32,
    /// Device time, µs since boot.
    pub time_us: u64,
    /// Flywheel speed, rad/s.
    pub speed_rad_s: f32,
    /// Motor current, A.
    pub current_a: f32,
    /// Applied motor voltage, V.
    pub voltage_v: f32,
    /// Speed reference, rad/s.
    pub reference_rad_s: f32,
    /// Phase name: idle, spin_up, hold, brake, stopping, fault, open_loop.
    #[serde(with = "phase_name")]
    pub phase: Phase,
}

/// The device's phase, written in recordings by its snake-case name
/// ([`Phase::name`]): one enum for the wire and the recordings.
pub use hopbench_protocol::Phase;

/// Serde for a [`Phase`] as its snake-case name (`#[serde(with = "phase_name")]`).
pub mod phase_name {
    use hopbench_protocol::Phase;
    use serde::{Deserialize, Deserializer, Serializer};

    /// Writes the phase's name.
    pub fn serialize<S: Serializer>(p: &Phase, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(p.name())
    }

    /// Reads a phase name, refusing unknown ones.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Phase, D::Error> {
        let name = <std::borrow::Cow<'de, str>>::deserialize(d)?;
        Phase::from_name(&name).ok_or_else(|| {
            serde::de::Error::unknown_variant(
                &name,
                &[
                    "idle",
                    "spin_up",
                    "hold",
                    "brake",
                    "stopping",
                    "fault",
                    "open_loop",
                ],
            )
        })
    }
}

impl From<&hopbench_protocol::Sample> for TelemetryRecord {
    fn from(s: &hopbench_protocol::Sample) -> Self {
        Self {
            index: s.index,
            time_us: s.time_us,
            speed_rad_s: s.speed_rad_s,
            current_a: s.current_a,
            voltage_v: s.voltage_v,
            reference_rad_s: s.reference_rad_s,
            phase: s.phase,
        }
    }
}

/// One message on `/events`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventRecord {
    /// Device tick index (0 for host-side events such as a Nack with no tick).
    pub index: u32,
    /// Device time, µs since boot.
    pub time_us: u64,
    /// What happened.
    #[serde(flatten)]
    pub kind: EventKindRecord,
}

/// The kinds of [`EventRecord`], tagged by `kind`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EventKindRecord {
    /// Phase change: `from` and `to` phase names.
    PhaseChange {
        /// Phase left.
        #[serde(with = "phase_name")]
        from: Phase,
        /// Phase entered.
        #[serde(with = "phase_name")]
        to: Phase,
    },
    /// A device safety trip.
    Fault {
        /// Fault code in snake case (overspeed, overcurrent, stall, supply, sensor,
        /// emergency_stop, reverse_motion).
        code: String,
        /// Offending measurement.
        value: f32,
    },
    /// The speed settled at the target: it stayed within the settle tolerance for the
    /// hold time (the device's decision).
    Settled {
        /// Speed when settled, rad/s.
        speed_rad_s: f32,
    },
    /// The host started the brake on its settle timeout: the speed had not stayed
    /// within the settle tolerance for the hold time (host-side, `index` 0). Absent
    /// from recordings made before it existed: there a brake with no `settled` event
    /// before it fired on the timeout too (the host brakes on nothing else).
    SettleTimeout {
        /// Last speed measured before the brake, rad/s.
        speed_rad_s: f32,
        /// Device time from the spin-up command to the brake, s.
        waited_s: f64,
    },
    /// The device's host watchdog expired.
    WatchdogExpired,
    /// Faults were cleared.
    FaultCleared,
    /// The device refused a request.
    Nack {
        /// The request (e.g. "spin_up").
        request: String,
        /// The reason in snake case (e.g. "out_of_limits").
        reason: String,
    },
}

impl From<&hopbench_protocol::Event> for EventRecord {
    fn from(e: &hopbench_protocol::Event) -> Self {
        use hopbench_protocol::EventKind as K;
        let kind = match e.kind {
            K::PhaseChange { from, to } => EventKindRecord::PhaseChange { from, to },
            K::Fault { code, value } => EventKindRecord::Fault {
                code: code.name().into(),
                value,
            },
            K::Settled { speed_rad_s } => EventKindRecord::Settled { speed_rad_s },
            K::WatchdogExpired => EventKindRecord::WatchdogExpired,
            K::FaultCleared => EventKindRecord::FaultCleared,
        };
        EventRecord {
            index: e.index,
            time_us: e.time_us,
            kind,
        }
    }
}

/// One message on `/experiment`: a `start` when the experiment begins, an `end` when
/// it finishes or is aborted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ExperimentRecord {
    /// Parameters at start.
    Start(ExperimentStart),
    /// Outcome and link statistics at the end.
    End(ExperimentEnd),
}

/// What was asked of the device.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExperimentStart {
    /// Experiment identifier, unique within a campaign (e.g. "s+15_d100_r03").
    pub id: String,
    /// Host wall-clock epoch for log times: ns since the Unix epoch at device time 0.
    pub epoch_ns: u64,
    /// Commanded flywheel speed omega_f, rad/s.
    pub omega_target_rad_s: f64,
    /// Commanded braking time dt, s; `null` for maximum effort.
    pub brake_time_s: Option<f64>,
    /// Braking time the plan expects, s, when it is not the commanded ramp's (a
    /// planner that allows for the loop's lag); `null` otherwise. Absent from
    /// recordings made before it existed. Read through
    /// [`ExperimentStart::planned_brake_time`].
    #[serde(default)]
    pub planned_brake_time_s: Option<f64>,
    /// Spin-up ramp rate, rad/s^2.
    pub ramp_rad_s2: f64,
    /// Settle tolerance, rad/s.
    pub settle_tolerance_rad_s: f64,
    /// Hold time, s.
    pub hold_s: f64,
    /// Telemetry decimation (1 = every tick).
    pub decimation: u32,
    /// Control period, s.
    pub sample_time_s: f64,
    /// Surface slope beta of the planned hop, deg, if the experiment is a hop.
    pub slope_deg: Option<f64>,
    /// Target distance of the planned hop, m, if the experiment is a hop.
    pub target_m: Option<f64>,
}

impl ExperimentStart {
    /// The braking time the experiment was planned to take, s: the plan's own figure
    /// when recorded, else the commanded ramp's (every planner commands the braking
    /// time it plans); `None` for a maximum-effort brake without one (not available).
    pub fn planned_brake_time(&self) -> Option<f64> {
        self.planned_brake_time_s.or(self.brake_time_s)
    }
}

/// How the experiment ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExperimentEnd {
    /// Experiment identifier, as in the start message.
    pub id: String,
    /// `completed` or `aborted`.
    pub outcome: Outcome,
    /// Why it was aborted (device unplugged, fault, Nack, interrupted), if it was.
    pub reason: Option<String>,
    /// Telemetry samples recorded.
    pub samples: u64,
    /// Samples missing according to the sample indices.
    pub samples_lost: u64,
    /// Host-side link counters at the end.
    pub host_link: LinkRecord,
    /// Device-side link counters at the end, if a Status could be read.
    pub device_link: Option<LinkRecord>,
}

/// Whether an experiment ran to its end.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Spin-up, hold and brake ran and the flywheel stopped.
    Completed,
    /// Something ended it early; see `reason`.
    Aborted,
}

/// Link counters, on `/link` and inside [`ExperimentEnd`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct LinkRecord {
    /// Device time when read, µs.
    pub time_us: u64,
    /// Frames that passed every check.
    pub frames_received: u32,
    /// Frames with a bad CRC.
    pub bad_crc: u32,
    /// Frames with bad COBS.
    pub bad_cobs: u32,
    /// Frames that did not decode.
    pub undecodable: u32,
    /// Oversize frames.
    pub oversize: u32,
    /// Frames of another protocol version.
    pub wrong_version: u32,
    /// Frames lost per the sequence numbers.
    pub sequence_gaps: u32,
    /// Frames sent.
    pub frames_sent: u32,
    /// Telemetry samples dropped by a full transmit buffer.
    pub telemetry_dropped: u32,
    /// Device only (0 on the host): control ticks that ran into the next period.
    /// Absent from recordings made before protocol version 2, read as 0.
    #[serde(default)]
    pub tick_overruns: u32,
    /// Device only (0 on the host and on the mock): longest control tick since
    /// boot, µs. Absent from recordings made before protocol version 2, read as 0.
    #[serde(default)]
    pub longest_tick_us: u32,
    /// Host only (0 on the device): frames received twice and dropped (the copy had
    /// the sequence number of the frame before it). Absent from recordings made before
    /// protocol version 3, read as 0.
    #[serde(default)]
    pub duplicates: u32,
}

impl LinkRecord {
    /// The record of `counters` read at device time `time_us`.
    pub fn from_counters(time_us: u64, c: &hopbench_protocol::LinkCounters) -> Self {
        Self {
            time_us,
            frames_received: c.frames_received,
            bad_crc: c.bad_crc,
            bad_cobs: c.bad_cobs,
            undecodable: c.undecodable,
            oversize: c.oversize,
            wrong_version: c.wrong_version,
            sequence_gaps: c.sequence_gaps,
            frames_sent: c.frames_sent,
            telemetry_dropped: c.telemetry_dropped,
            tick_overruns: c.tick_overruns,
            longest_tick_us: c.longest_tick_us,
            duplicates: 0,
        }
    }
}

/// Keys of the [`METADATA_RUN`] metadata record (all values are strings).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RunMetadata {
    /// hopbench host version.
    pub host_version: String,
    /// Firmware version reported by the device.
    pub firmware_version: String,
    /// Firmware build id reported by the device.
    pub build_id: String,
    /// Device id, hex.
    pub device_id: String,
    /// Protocol version.
    pub protocol_version: String,
    /// Schema fingerprint, `0x` hex.
    pub schema_fingerprint: String,
    /// Controller gains as JSON `{"k1":..,"k2":..,"g":..,"sample_time_s":..}`.
    pub controller: String,
    /// The kind of controller configured: `paper`, `state-feedback`, `integral`, or
    /// `gains` for explicit gains (empty when the recording did not say).
    #[serde(default)]
    pub controller_kind: String,
    /// Its gains as JSON `{"k1":..,"k2":..,"g":..,"ki":..}` (`null` before a
    /// Configure; empty when the recording did not say).
    #[serde(default)]
    pub controller_gains: String,
}
