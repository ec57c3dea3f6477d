//! Link fault injection for the mock device: what a flaky USB cable or a stuck
//! board does to the bytes the host receives.
//!
//! Faults act on the device-to-host byte stream, frame by frame, with a seeded
//! generator of their own, so a run is reproducible bit for bit and independent of
//! the plant's noise. Two act elsewhere: a device reset ([`FaultConfig::reset_at_ms`],
//! the board rebooting) and the loss of every frame of one host request
//! ([`FaultConfig::drop_request`], on the host-to-device side).
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

/// The names of the host requests ([`hopbench_protocol::HostMessage::name`]) that
/// [`FaultConfig::drop_request`] accepts.
pub const REQUEST_NAMES: [&str; 11] = [
    "hello",
    "ping",
    "configure",
    "spin_up",
    "brake",
    "stop",
    "emergency_stop",
    "heartbeat",
    "get_status",
    "clear_fault",
    "open_loop",
];

/// What to inject (all off by default).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct FaultConfig {
    /// Seed of the fault generator.
    pub seed: u64,
    /// Probability that a byte is dropped.
    pub drop_rate: f64,
    /// Probability that a byte is corrupted (one bit flipped).
    pub corrupt_rate: f64,
    /// Probability that a frame is held back for `delay_ms` of wall time.
    pub delay_rate: f64,
    /// How long a delayed frame waits, ms.
    pub delay_ms: u64,
    /// After this many frames the device freezes (no ticks, no bytes)...
    pub stall_after_frames: Option<u64>,
    /// ...for this long, ms of wall time.
    pub stall_ms: u64,
    /// After this many frames the device disconnects (the cable is pulled).
    pub disconnect_after_frames: Option<u64>,
    /// Probability that a frame is sent twice (the copy right after it).
    pub duplicate_rate: f64,
    /// The device resets at this device time, ms since the mock's clock started: the
    /// firmware boots again (sequence numbers and the clock from 0, no handshake, the
    /// default configuration) and the bridge is off, so the motor coasts. Once.
    pub reset_at_ms: Option<u64>,
    /// Every frame of the host request of this name ([`REQUEST_NAMES`]) is lost on
    /// its way to the device: the firmware never sees it.
    pub drop_request: Option<&'static str>,
}

/// Why a fault configuration was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum FaultError {
    /// A request name that is not one of [`REQUEST_NAMES`].
    #[error("no host request is named {0:?}; the names are {names}", names = REQUEST_NAMES.join(", "))]
    UnknownRequest(String),
    /// A rate outside [0, 1].
    #[error("{name} = {value} must be a probability between 0 and 1")]
    Rate {
        /// The option.
        name: &'static str,
        /// Its value.
        value: f64,
    },
}

impl FaultConfig {
    /// Checks that every rate is a probability.
    pub fn validate(&self) -> Result<(), FaultError> {
        for (name, value) in [
            ("drop rate", self.drop_rate),
            ("corrupt rate", self.corrupt_rate),
            ("delay rate", self.delay_rate),
            ("duplicate rate", self.duplicate_rate),
        ] {
            if !(0.0..=1.0).contains(&value) {
                return Err(FaultError::Rate { name, value });
            }
        }
        Ok(())
    }

    /// The request name `name` as [`FaultConfig::drop_request`] takes it.
    pub fn request_name(name: &str) -> Result<&'static str, FaultError> {
        REQUEST_NAMES
            .into_iter()
            .find(|n| *n == name)
            .ok_or_else(|| FaultError::UnknownRequest(name.to_string()))
    }

    /// Whether any byte-level fault is on (the fast path skips the generator).
    fn touches_bytes(&self) -> bool {
        self.drop_rate > 0.0 || self.corrupt_rate > 0.0
    }
}

/// What the injector decided for one outgoing frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameFate {
    /// Send it (possibly altered) now.
    Send,
    /// Send it after the given wall-clock delay, ms.
    Delay(u64),
    /// Send it, then freeze for the given wall-clock time, ms.
    StallAfter(u64),
    /// Do not send it; disconnect.
    Disconnect,
}

/// Counts of what was injected, for tests and the mock's summary.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct FaultCounts {
    /// Frames that went through the injector.
    pub frames: u64,
    /// Bytes dropped.
    pub bytes_dropped: u64,
    /// Bytes corrupted.
    pub bytes_corrupted: u64,
    /// Frames delayed.
    pub frames_delayed: u64,
    /// Stalls performed.
    pub stalls: u64,
    /// Frames sent twice.
    pub frames_duplicated: u64,
    /// Device resets.
    pub resets: u64,
    /// Host frames lost by [`FaultConfig::drop_request`].
    pub requests_dropped: u64,
}

/// Applies a [`FaultConfig`] to outgoing frames.
#[derive(Debug, Clone)]
pub struct FaultInjector {
    config: FaultConfig,
    rng: ChaCha8Rng,
    counts: FaultCounts,
    stalled: bool,
}

impl FaultInjector {
    /// An injector for `config` (validated).
    pub fn new(config: FaultConfig) -> Result<Self, FaultError> {
        config.validate()?;
        Ok(Self {
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            config,
            counts: FaultCounts::default(),
            stalled: false,
        })
    }

    /// What was injected so far.
    pub fn counts(&self) -> FaultCounts {
        self.counts
    }

    /// Counts a device reset.
    pub fn count_reset(&mut self) {
        self.counts.resets += 1;
    }

    /// Counts a host frame lost by [`FaultConfig::drop_request`].
    pub fn count_request_dropped(&mut self) {
        self.counts.requests_dropped += 1;
    }

    /// Passes one whole frame: appends what survives to `out` and says what else
    /// to do with it.
    pub fn apply(&mut self, frame: &[u8], out: &mut Vec<u8>) -> FrameFate {
        if let Some(n) = self.config.disconnect_after_frames {
            if self.counts.frames >= n {
                return FrameFate::Disconnect;
            }
        }
        self.counts.frames += 1;
        if self.config.touches_bytes() {
            for &b in frame {
                if self.config.drop_rate > 0.0 && self.rng.gen_bool(self.config.drop_rate) {
                    self.counts.bytes_dropped += 1;
                    continue;
                }
                if self.config.corrupt_rate > 0.0 && self.rng.gen_bool(self.config.corrupt_rate) {
                    self.counts.bytes_corrupted += 1;
                    out.push(b ^ (1 << self.rng.gen_range(0..8)));
                    continue;
                }
                out.push(b);
            }
        } else {
            out.extend_from_slice(frame);
        }
        if self.config.duplicate_rate > 0.0 && self.rng.gen_bool(self.config.duplicate_rate) {
            self.counts.frames_duplicated += 1;
            out.extend_from_slice(frame);
        }
        if let Some(n) = self.config.stall_after_frames {
            if !self.stalled && self.counts.frames >= n {
                self.stalled = true;
                self.counts.stalls += 1;
                return FrameFate::StallAfter(self.config.stall_ms);
            }
        }
        if self.config.delay_rate > 0.0 && self.rng.gen_bool(self.config.delay_rate) {
            self.counts.frames_delayed += 1;
            return FrameFate::Delay(self.config.delay_ms);
        }
        FrameFate::Send
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_faults_pass_bytes_unchanged() {
        let mut f = FaultInjector::new(FaultConfig::default()).unwrap();
        let mut out = Vec::new();
        assert_eq!(f.apply(b"abc\0", &mut out), FrameFate::Send);
        assert_eq!(out, b"abc\0");
    }

    #[test]
    fn corruption_and_drops_follow_their_rates_and_the_seed() {
        let cfg = FaultConfig {
            seed: 4,
            corrupt_rate: 0.01,
            drop_rate: 0.005,
            ..FaultConfig::default()
        };
        let frame = [0x55u8; 100];
        let run = || {
            let mut f = FaultInjector::new(cfg).unwrap();
            let mut out = Vec::new();
            for _ in 0..1000 {
                f.apply(&frame, &mut out);
            }
            (out, f.counts())
        };
        let (a, ca) = run();
        let (b, cb) = run();
        assert_eq!((&a, ca), (&b, cb), "reproducible");
        assert!((700..1300).contains(&ca.bytes_corrupted), "{ca:?}");
        assert!((300..700).contains(&ca.bytes_dropped), "{ca:?}");
        assert_eq!(a.len() as u64, 100_000 - ca.bytes_dropped);
        let changed = a.iter().filter(|&&x| x != 0x55).count() as u64;
        assert_eq!(changed, ca.bytes_corrupted);
    }

    #[test]
    fn disconnect_and_stall_happen_after_n_frames() {
        let mut f = FaultInjector::new(FaultConfig {
            stall_after_frames: Some(2),
            stall_ms: 30,
            disconnect_after_frames: Some(3),
            ..FaultConfig::default()
        })
        .unwrap();
        let mut out = Vec::new();
        assert_eq!(f.apply(b"a\0", &mut out), FrameFate::Send);
        assert_eq!(f.apply(b"b\0", &mut out), FrameFate::StallAfter(30));
        assert_eq!(f.apply(b"c\0", &mut out), FrameFate::Send, "stalls once");
        assert_eq!(f.apply(b"d\0", &mut out), FrameFate::Disconnect);
        assert_eq!(out, b"a\0b\0c\0");
    }

    #[test]
    fn a_duplicated_frame_is_sent_twice_at_its_rate() {
        let cfg = FaultConfig {
            seed: 9,
            duplicate_rate: 0.1,
            ..FaultConfig::default()
        };
        let mut f = FaultInjector::new(cfg).unwrap();
        let mut out = Vec::new();
        for k in 0..1000u32 {
            let frame = [1 + (k % 200) as u8, 0];
            let before = out.len();
            f.apply(&frame, &mut out);
            let sent = &out[before..];
            assert!(sent == frame || sent == [frame, frame].concat(), "{sent:?}");
        }
        let c = f.counts();
        assert!((60..140).contains(&c.frames_duplicated), "{c:?}");
        assert_eq!(out.len() as u64, 2 * (1000 + c.frames_duplicated));
        let every = FaultInjector::new(FaultConfig {
            duplicate_rate: 1.0,
            ..FaultConfig::default()
        });
        let mut out = Vec::new();
        every.unwrap().apply(b"ab\0", &mut out);
        assert_eq!(out, b"ab\0ab\0");
    }

    #[test]
    fn requests_are_named_as_the_protocol_names_them() {
        use hopbench_protocol::{Brake, HostMessage, SpinUp};
        assert_eq!(FaultConfig::request_name("brake"), Ok("brake"));
        let config = hopbench_firmware::DeviceParams::mkr1000_default().default_config;
        let spin = SpinUp {
            target_rad_s: 1.0,
            ramp_rad_s2: 1.0,
            settle_tolerance_rad_s: 1.0,
            hold_ms: 1,
        };
        let every = [
            HostMessage::Hello {
                protocol_version: 0,
            },
            HostMessage::Ping { nonce: 0 },
            HostMessage::Configure(config),
            HostMessage::SpinUp(spin),
            HostMessage::Brake(Brake::MaxEffort),
            HostMessage::Stop,
            HostMessage::EmergencyStop,
            HostMessage::Heartbeat,
            HostMessage::GetStatus,
            HostMessage::ClearFault,
            HostMessage::OpenLoop(hopbench_protocol::OpenLoop {
                voltage_v: 1.0,
                duration_ms: 1,
            }),
        ];
        let names: Vec<&str> = every.iter().map(|m| m.name()).collect();
        assert_eq!(names, REQUEST_NAMES);
        let e = FaultConfig::request_name("brakes").unwrap_err();
        assert_eq!(
            e.to_string(),
            format!(
                "no host request is named \"brakes\"; the names are {}",
                REQUEST_NAMES.join(", ")
            )
        );
    }

    #[test]
    fn rates_must_be_probabilities() {
        let e = FaultInjector::new(FaultConfig {
            corrupt_rate: 1.5,
            ..FaultConfig::default()
        })
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "corrupt rate = 1.5 must be a probability between 0 and 1"
        );
        let e = FaultConfig {
            duplicate_rate: -0.1,
            ..FaultConfig::default()
        }
        .validate()
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "duplicate rate = -0.1 must be a probability between 0 and 1"
        );
    }
}
