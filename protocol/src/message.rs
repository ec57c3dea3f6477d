//! Every message of the protocol, host to device ([`HostMessage`]) and device to
//! host ([`DeviceMessage`]).
//!
//! This module is the single source of truth for the wire format: the firmware and
//! the host both use these types, and the [`crate::SCHEMA_FINGERPRINT`] is derived
//! from them. Units are SI and appear in every field name (`_rad_s`, `_a`, `_v`,
//! `_us`, `_ms`). Changing any type here changes the fingerprint; the test in
//! `fingerprint.rs` fails until the constant is updated.

use heapless::{String, Vec};
use postcard_schema::Schema;
use serde::{Deserialize, Serialize};

/// Most telemetry samples one [`TelemetryBatch`] carries.
pub const TELEMETRY_BATCH_MAX: usize = 8;
/// Longest firmware version or build id string, in bytes.
pub const VERSION_STR_MAX: usize = 24;

/// A message from the host to the device. Every one is answered with an
/// [`DeviceMessage::Ack`] or [`DeviceMessage::Nack`] carrying the frame's sequence
/// number, except `Hello` (answered by [`DeviceMessage::HelloAck`]), `Ping`
/// (answered by [`DeviceMessage::Pong`]) and `GetStatus` (answered by
/// [`DeviceMessage::Status`]); those replies carry the request's sequence number too.
#[derive(Serialize, Deserialize, Schema, Debug, Clone, PartialEq)]
pub enum HostMessage {
    /// Opens a session; the device answers with its identity and limits.
    Hello {
        /// The host's [`crate::PROTOCOL_VERSION`].
        protocol_version: u16,
    },
    /// Round-trip check; answered by [`DeviceMessage::Pong`] with the same nonce.
    Ping {
        /// Any value, echoed back.
        nonce: u32,
    },
    /// Sets controller gains, limits, telemetry rate and the watchdog. Only in Idle.
    Configure(Config),
    /// Starts a spin-up to a target speed, then holds it. Only in Idle, configured.
    SpinUp(SpinUp),
    /// Brakes the flywheel to zero. Only in Hold (or SpinUp once settled).
    Brake(Brake),
    /// Controlled stop: ramps the speed down and returns to Idle.
    Stop,
    /// Outputs off at once; latches the `EmergencyStop` fault.
    EmergencyStop,
    /// Keeps the device's host-link watchdog fed; carries nothing else.
    Heartbeat,
    /// Asks for a [`DeviceMessage::Status`].
    GetStatus,
    /// Clears latched faults and returns Fault to Idle, if the speed is zero.
    ClearFault,
    /// A bounded open-loop voltage pulse, for commissioning checks (direction,
    /// current sign, back-emf). Only in Idle, configured. Refused with
    /// `NackReason::OutOfLimits` above [`OPEN_LOOP_MAX_V`] or [`OPEN_LOOP_MAX_MS`];
    /// ends by itself (back to Idle), and every safety trip and the watchdog watch it.
    OpenLoop(OpenLoop),
}

/// The largest voltage an [`OpenLoop`] pulse may apply, V: small enough that the
/// paper's motor (11.36 ohm) draws at most 0.27 A from rest.
pub const OPEN_LOOP_MAX_V: f32 = 3.0;
/// The longest [`OpenLoop`] pulse, ms.
pub const OPEN_LOOP_MAX_MS: u32 = 1000;

/// An open-loop voltage pulse ([`HostMessage::OpenLoop`]).
#[derive(Serialize, Deserialize, Schema, Debug, Clone, Copy, PartialEq)]
pub struct OpenLoop {
    /// Voltage to apply, V: finite, positive and at most [`OPEN_LOOP_MAX_V`] (and
    /// the configured maximum voltage).
    pub voltage_v: f32,
    /// How long, ms: 1 to [`OPEN_LOOP_MAX_MS`].
    pub duration_ms: u32,
}

impl HostMessage {
    /// The snake-case name of the request, as recordings and messages write it.
    pub const fn name(&self) -> &'static str {
        match self {
            HostMessage::Hello { .. } => "hello",
            HostMessage::Ping { .. } => "ping",
            HostMessage::Configure(_) => "configure",
            HostMessage::SpinUp(_) => "spin_up",
            HostMessage::Brake(_) => "brake",
            HostMessage::Stop => "stop",
            HostMessage::EmergencyStop => "emergency_stop",
            HostMessage::Heartbeat => "heartbeat",
            HostMessage::GetStatus => "get_status",
            HostMessage::ClearFault => "clear_fault",
            HostMessage::OpenLoop(_) => "open_loop",
        }
    }
}

/// Controller and safety configuration ([`HostMessage::Configure`]).
#[derive(Serialize, Deserialize, Schema, Debug, Clone, Copy, PartialEq)]
pub struct Config {
    /// State-feedback gain on the flywheel speed, V per rad/s (u = -K x + G r).
    pub k1: f32,
    /// State-feedback gain on the motor current, V per A.
    pub k2: f32,
    /// Reference gain, V per rad/s.
    pub g: f32,
    /// Integral gain, V per rad: the controller adds `ki` times the integral of the
    /// speed error (reference minus speed) over time, u = -K x + G r + ki ∫(r - omega) dt.
    /// 0 is plain state feedback (no integral action).
    pub ki: f32,
    /// Control period the gains were designed for, in microseconds.
    pub sample_time_us: u32,
    /// Overspeed trip threshold, rad/s.
    pub max_speed_rad_s: f32,
    /// Largest voltage the controller may apply, V (at most the supply voltage).
    pub max_voltage_v: f32,
    /// Overcurrent trip threshold, A.
    pub max_current_a: f32,
    /// Send one telemetry sample every this many ticks (1 = every tick).
    pub telemetry_decimation: u16,
    /// Host silence after which the device stops the motor, ms; at least 1 (the device
    /// refuses 0, which would disable its watchdog, with `NackReason::BadParameter`).
    pub watchdog_timeout_ms: u32,
}

/// Spin-up profile ([`HostMessage::SpinUp`]).
#[derive(Serialize, Deserialize, Schema, Debug, Clone, Copy, PartialEq)]
pub struct SpinUp {
    /// Flywheel speed to reach and hold, rad/s (omega_f).
    pub target_rad_s: f32,
    /// Slope of the reference ramp, rad/s^2.
    pub ramp_rad_s2: f32,
    /// The speed counts as settled within this distance of the target, rad/s.
    pub settle_tolerance_rad_s: f32,
    /// How long the speed must stay settled before Hold reports ready, ms.
    pub hold_ms: u32,
}

/// How to brake ([`HostMessage::Brake`]).
#[derive(Serialize, Deserialize, Schema, Debug, Clone, Copy, PartialEq)]
pub enum Brake {
    /// Linear reference ramp from the held speed to zero over the duration.
    Ramp {
        /// Braking time dt, microseconds.
        duration_us: u32,
    },
    /// Full voltage inversion until the flywheel stops (the winding shorted instead
    /// when the brake starts below the device's floor, 50 rad/s on the bench).
    MaxEffort,
}

/// A message from the device to the host.
#[derive(Serialize, Deserialize, Schema, Debug, Clone, PartialEq)]
pub enum DeviceMessage {
    /// Answer to [`HostMessage::Hello`].
    HelloAck(HelloAck),
    /// Answer to [`HostMessage::Ping`].
    Pong {
        /// Sequence number of the Ping.
        seq: u32,
        /// The Ping's nonce.
        nonce: u32,
    },
    /// The request with this sequence number was accepted.
    Ack {
        /// Sequence number of the request.
        seq: u32,
    },
    /// The request with this sequence number was refused; nothing changed.
    Nack {
        /// Sequence number of the request (0 when the request could not be decoded).
        seq: u32,
        /// Why.
        reason: NackReason,
    },
    /// One or more consecutive telemetry samples.
    Telemetry(TelemetryBatch),
    /// A phase change, a fault or another notable event.
    Event(Event),
    /// Answer to [`HostMessage::GetStatus`].
    Status(Status),
}

/// The device's identity and limits ([`DeviceMessage::HelloAck`]).
#[derive(Serialize, Deserialize, Schema, Debug, Clone, PartialEq)]
pub struct HelloAck {
    /// Sequence number of the Hello.
    pub seq: u32,
    /// The device's [`crate::PROTOCOL_VERSION`].
    pub protocol_version: u16,
    /// The device's [`crate::SCHEMA_FINGERPRINT`].
    pub schema_fingerprint: u32,
    /// Firmware version (semver).
    pub firmware_version: String<VERSION_STR_MAX>,
    /// Firmware build identifier (e.g. a git hash).
    pub build_id: String<VERSION_STR_MAX>,
    /// Unique device identifier (the SAMD21 serial number on the board).
    pub device_id: [u8; 16],
    /// Control period, microseconds.
    pub sample_time_us: u32,
    /// Hard limits of the device and its supply.
    pub limits: Limits,
}

/// Hard limits of the device; a `Configure` or profile outside them is refused.
#[derive(Serialize, Deserialize, Schema, Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Supply voltage, V.
    pub supply_voltage_v: f32,
    /// Supply current limit, A.
    pub supply_current_a: f32,
    /// Highest speed a profile may command, rad/s.
    pub max_speed_rad_s: f32,
    /// Highest current trip threshold a Configure may set, A.
    pub max_current_a: f32,
}

/// Why a request was refused ([`DeviceMessage::Nack`]).
#[derive(Serialize, Deserialize, Schema, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NackReason {
    /// The command is not valid in the current phase.
    InvalidInState,
    /// A value is outside the device's limits.
    OutOfLimits,
    /// A value is not a finite, positive number where one is required.
    BadParameter,
    /// A fault is latched; clear it first.
    Faulted,
    /// A profile was requested before a Configure.
    NotConfigured,
    /// The Hello's protocol version differs from the device's.
    VersionMismatch,
    /// The request frame could not be decoded.
    Undecodable,
    /// The request was not carried out: as many replies as the device keeps
    /// (`REPLIES_WAITING_MAX` in the firmware's link) were already waiting for its
    /// transmitter. Send it again once earlier replies have arrived.
    Busy,
}

impl NackReason {
    /// Every reason, in wire order.
    pub const ALL: [NackReason; 8] = [
        NackReason::InvalidInState,
        NackReason::OutOfLimits,
        NackReason::BadParameter,
        NackReason::Faulted,
        NackReason::NotConfigured,
        NackReason::VersionMismatch,
        NackReason::Undecodable,
        NackReason::Busy,
    ];

    /// The snake-case name used in recordings, logs and error messages.
    pub const fn name(self) -> &'static str {
        match self {
            NackReason::InvalidInState => "invalid_in_state",
            NackReason::OutOfLimits => "out_of_limits",
            NackReason::BadParameter => "bad_parameter",
            NackReason::Faulted => "faulted",
            NackReason::NotConfigured => "not_configured",
            NackReason::VersionMismatch => "version_mismatch",
            NackReason::Undecodable => "undecodable",
            NackReason::Busy => "busy",
        }
    }
}

/// Phase of the device's profile state machine.
#[derive(Serialize, Deserialize, Schema, Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Phase {
    /// Outputs off, waiting for a command.
    #[default]
    Idle,
    /// Reference ramping up to the target.
    SpinUp,
    /// Reference at the target.
    Hold,
    /// Braking to zero.
    Brake,
    /// Controlled stop in progress.
    Stopping,
    /// Outputs off, a fault latched.
    Fault,
    /// An open-loop voltage pulse ([`HostMessage::OpenLoop`]) in progress.
    OpenLoop,
}

impl Phase {
    /// Every phase, in wire order.
    pub const ALL: [Phase; 7] = [
        Phase::Idle,
        Phase::SpinUp,
        Phase::Hold,
        Phase::Brake,
        Phase::Stopping,
        Phase::Fault,
        Phase::OpenLoop,
    ];

    /// The phase named `name` (as [`Phase::name`] writes it), if any.
    pub fn from_name(name: &str) -> Option<Phase> {
        Phase::ALL.into_iter().find(|p| p.name() == name)
    }

    /// The snake-case name used in recordings and logs.
    pub const fn name(self) -> &'static str {
        match self {
            Phase::Idle => "idle",
            Phase::SpinUp => "spin_up",
            Phase::Hold => "hold",
            Phase::Brake => "brake",
            Phase::Stopping => "stopping",
            Phase::Fault => "fault",
            Phase::OpenLoop => "open_loop",
        }
    }
}

/// One control-tick sample.
#[derive(Serialize, Deserialize, Schema, Debug, Clone, Copy, PartialEq, Default)]
pub struct Sample {
    /// Tick counter since boot; consecutive samples differ by the decimation.
    pub index: u32,
    /// Device time at the tick, microseconds since boot.
    pub time_us: u64,
    /// Estimated flywheel speed, rad/s.
    pub speed_rad_s: f32,
    /// Measured motor current, A.
    pub current_a: f32,
    /// Voltage applied to the motor, V (negative when braking by inversion).
    pub voltage_v: f32,
    /// Speed reference, rad/s.
    pub reference_rad_s: f32,
    /// Phase at the tick.
    pub phase: Phase,
}

/// Consecutive telemetry samples ([`DeviceMessage::Telemetry`]).
#[derive(Serialize, Deserialize, Schema, Debug, Clone, PartialEq, Default)]
pub struct TelemetryBatch {
    /// 1 to [`TELEMETRY_BATCH_MAX`] samples, oldest first.
    pub samples: Vec<Sample, TELEMETRY_BATCH_MAX>,
}

/// Something the host should know about ([`DeviceMessage::Event`]).
#[derive(Serialize, Deserialize, Schema, Debug, Clone, Copy, PartialEq)]
pub struct Event {
    /// Device time, microseconds since boot.
    pub time_us: u64,
    /// Tick index at which it happened.
    pub index: u32,
    /// What happened.
    pub kind: EventKind,
}

/// The kinds of [`Event`].
#[derive(Serialize, Deserialize, Schema, Debug, Clone, Copy, PartialEq)]
pub enum EventKind {
    /// The profile state machine moved between phases.
    PhaseChange {
        /// Phase left.
        from: Phase,
        /// Phase entered.
        to: Phase,
    },
    /// A safety check tripped; outputs are off and the fault is latched.
    Fault {
        /// Which check.
        code: FaultCode,
        /// The offending measurement (rad/s, A or V per the code).
        value: f32,
    },
    /// The speed stayed within tolerance of the target for the hold time.
    Settled {
        /// Speed when settled, rad/s.
        speed_rad_s: f32,
    },
    /// The host was silent for the watchdog timeout; a controlled stop began.
    WatchdogExpired,
    /// Latched faults were cleared by [`HostMessage::ClearFault`].
    FaultCleared,
}

/// Safety checks that can trip ([`EventKind::Fault`], [`Status::latched_faults`]).
#[derive(Serialize, Deserialize, Schema, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FaultCode {
    /// Speed above the configured maximum.
    Overspeed,
    /// Current magnitude above the configured maximum.
    Overcurrent,
    /// Large voltage applied but no motion for the stall window.
    Stall,
    /// Commanded or measured supply outside the supply's limits.
    Supply,
    /// A sensor returned an implausible value (NaN, out of range).
    Sensor,
    /// The host sent EmergencyStop.
    EmergencyStop,
    /// The measured speed moved against a large applied voltage for the reverse
    /// window: a reversed encoder or motor, which closed loop would run away with.
    ReverseMotion,
}

impl FaultCode {
    /// Every code, in wire order.
    pub const ALL: [FaultCode; 7] = [
        FaultCode::Overspeed,
        FaultCode::Overcurrent,
        FaultCode::Stall,
        FaultCode::Supply,
        FaultCode::Sensor,
        FaultCode::EmergencyStop,
        FaultCode::ReverseMotion,
    ];

    /// The snake-case name used in recordings, logs and the daemon's API.
    pub const fn name(self) -> &'static str {
        match self {
            FaultCode::Overspeed => "overspeed",
            FaultCode::Overcurrent => "overcurrent",
            FaultCode::Stall => "stall",
            FaultCode::Supply => "supply",
            FaultCode::Sensor => "sensor",
            FaultCode::EmergencyStop => "emergency_stop",
            FaultCode::ReverseMotion => "reverse_motion",
        }
    }

    /// This code's bit in [`Status::latched_faults`].
    pub const fn bit(self) -> u16 {
        1 << (self as u16)
    }
}

/// The device's state ([`DeviceMessage::Status`]).
#[derive(Serialize, Deserialize, Schema, Debug, Clone, Copy, PartialEq)]
pub struct Status {
    /// Sequence number of the GetStatus.
    pub seq: u32,
    /// Current phase.
    pub phase: Phase,
    /// Latched faults, one [`FaultCode::bit`] each.
    pub latched_faults: u16,
    /// Whether a Configure has been accepted.
    pub configured: bool,
    /// Device time, microseconds since boot.
    pub time_us: u64,
    /// The device's receive and transmit counters.
    pub link: crate::LinkCounters,
}
