//! `hopbench selftest`: commissioning checks that find wiring and sensor faults
//! before the first brake, open loop first.
//!
//! The sequence, on an open session ([`run`]), each step only if the ones before
//! leave it safe; every check is reported as pass, fail (likely cause and fix) or
//! skipped (why), and every sample and event is recorded:
//!
//! 1. link: the handshake and the schema fingerprint (the session passed both), a
//!    burst at the full telemetry rate (decimation 1) with no sample lost, and the
//!    round-trip time of [`ROUND_TRIPS`] status requests (a request the device
//!    answers at once in any phase; a flat-out mock too, as it ends its sync points);
//! 2. current sensor: its offset with the bridge off (at most [`OFFSET_LIMIT_A`]),
//!    and the sign of the current in the first [`CURRENT_SIGN_WINDOW_S`] of an
//!    open-loop pulse of [`PULSE_V`] for [`PULSE_MS`];
//! 3. direction: the same pulse must turn the wheel forward (the speed estimate of
//!    largest magnitude positive, at least [`MIN_PULSE_SPEED_RAD_S`]); with the current's sign this
//!    tells a swapped encoder (speed alone backwards), a reversed current sensor
//!    (current alone) and swapped motor leads (both: the sensor sits on a motor
//!    lead and moves with it);
//! 4. counts per revolution: the speed the device measures against the back-emf
//!    speed `(u - R i) / K` of the robot file's R and K over the pulse's last
//!    [`EMF_WINDOW_S`]; a ratio further than [`CPR_TOLERANCE`] from 1 is a wrong
//!    figure (line count or quadrature factor), its likely value named;
//! 5. motor parameters: `identify` on the self-test's own samples (bridge off,
//!    pulse, coast, and the closed-loop steps and stops, run after it and fitted at
//!    the end), with Coulomb friction and a sensor offset fitted, compared
//!    with the robot file: each well-determined parameter whose value, put in the
//!    robot file's motor, moves a controller gain by more than [`GAIN_CHANGE_LIMIT`]
//!    is named;
//! 6. closed loop: a step to [`CLOSED_LOOP_SPEED_RAD_S`] with the configured
//!    controller must come within the spin-up profile's settle tolerance of its final
//!    speed by the design's settling time times [`SETTLE_ALLOWANCE`], stay within
//!    [`STAY_BAND`] times it, and end
//!    within [`STEADY_ERROR_LIMIT`] of the target (state feedback without integral
//!    action holds the wheel below it by the friction the design leaves out);
//! 7. watchdog: with a [`SELFTEST_WATCHDOG_MS`] watchdog configured, the host goes
//!    quiet after a spin-up; the device must report the expiry within
//!    [`WATCHDOG_SLACK_MS`] of the timeout and stop;
//! 8. emergency stop: at the closed-loop speed, the wheel must be at rest (below
//!    [`REST_SPEED_RAD_S`]) within [`ESTOP_REST_LIMIT_S`] of the stop.
//!
//! A failed link, current offset, current sign, direction or counts-per-revolution
//! check stops the sequence: closed loop on a reversed sensor or a wrong speed scale
//! is the runaway the self-test is there to prevent. A motor that differs from its
//! robot file does not: its closed loop is still safe, only its gains are off.
//! In device time the whole sequence takes about 2.6 s (5108 samples on the mock).

pub mod report;

use std::time::{Duration, Instant};

use hopbench_model::design::{
    design, design_integral, simulate_step, simulate_step_integral, Plant as DesignPlant, PoleSpec,
    SimSpec,
};
use hopbench_model::experiment::{
    controller_gains, device_config, ConfigError, ControllerSpec, SpinUpProfile, PAPER_GAINS,
};
use hopbench_model::motor::MotorModel;
use hopbench_model::params::{MotorParams, Params};
use hopbench_protocol::{
    Config, DeviceMessage, Event, EventKind, FaultCode, HostMessage, OpenLoop, Phase, Sample,
    SpinUp, OPEN_LOOP_MAX_V, PROTOCOL_VERSION, SCHEMA_FINGERPRINT,
};
use hopbench_recording::schema::{EventRecord, ExperimentRecord, ExperimentStart, TelemetryRecord};
use hopbench_recording::writer::{Recorder, RecorderError};
use tokio_util::sync::CancellationToken;

use crate::identify::{self, Dataset, Extra, Fixed, Param, Series};
use crate::link::session::{SampleGaps, Session, SessionError};

pub use report::{Check, Report, Status};

/// Every check, in the order the sequence runs them.
pub const CHECKS: [&str; 12] = [
    "handshake",
    "fingerprint",
    "telemetry_burst",
    "round_trip",
    "current_offset",
    "current_sign",
    "direction",
    "counts_per_rev",
    "motor_parameters",
    "closed_loop",
    "watchdog",
    "emergency_stop",
];

/// Bridge off, full telemetry rate: the offset's average and the burst, s.
pub const OFFSET_WINDOW_S: f64 = 0.25;
/// Largest current-sensor offset with the bridge off, A (eight of the board's
/// 6.53 mA counts; the paper's motor draws 0.26 A from rest under [`PULSE_V`]).
pub const OFFSET_LIMIT_A: f64 = 0.05;
/// Status requests whose round trip is timed.
pub const ROUND_TRIPS: usize = 10;
/// Largest median round trip, ms of wall time (a USB CDC link answers within a few).
pub const ROUND_TRIP_LIMIT_MS: f64 = 50.0;
/// The open-loop pulse's voltage, V: the largest the device allows.
pub const PULSE_V: f32 = OPEN_LOOP_MAX_V;
/// The open-loop pulse's length, ms (about two mechanical time constants of the
/// paper's motor, J R / K^2 = 0.17 s).
pub const PULSE_MS: u32 = 300;
/// The start of the pulse whose mean current gives its sign, s (the current rises
/// within L/R = 0.7 ms and the back-emf has not yet taken much of the voltage).
pub const CURRENT_SIGN_WINDOW_S: f64 = 0.02;
/// Smallest mean current the pulse's start must draw, A, for its sign to count.
pub const MIN_PULSE_CURRENT_A: f64 = 0.03;
/// The end of the pulse whose mean speed gives its direction and the back-emf, s.
pub const EMF_WINDOW_S: f64 = 0.1;
/// Smallest speed the pulse must reach, rad/s, for the wheel to count as turning.
pub const MIN_PULSE_SPEED_RAD_S: f64 = 5.0;
/// Largest relative distance from 1 of the measured to back-emf speed ratio before
/// the counts per revolution count as wrong: a wrong line count or quadrature
/// factor is off by 2 or more, a motor whose K or R is 20 % off its file moves the
/// ratio by about as much, which the identification names.
pub const CPR_TOLERANCE: f64 = 0.3;
/// A parameter that moves a gain by more than this fraction is named, and fails the
/// motor-parameter check.
pub const GAIN_CHANGE_LIMIT: f64 = 0.1;
/// The closed-loop checks' speed, rad/s.
pub const CLOSED_LOOP_SPEED_RAD_S: f64 = 100.0;
/// The design's settling time times this is the most the step may take to settle:
/// the design's model leaves out the speed estimator's lag and the friction.
pub const SETTLE_ALLOWANCE: f64 = 1.5;
/// Once settled, the speed (averaged over [`SMOOTH_S`]) stays within this many
/// times the tolerance of its final value.
pub const STAY_BAND: f64 = 2.0;
/// The closed-loop check judges the speed averaged over this long, s.
pub const SMOOTH_S: f64 = 0.01;
/// Largest steady-state error of the closed-loop step, as a fraction of its target.
pub const STEADY_ERROR_LIMIT: f64 = 0.1;
/// How long after the settling time the speed must stay in the tolerance, s.
pub const SETTLE_HOLD_S: f64 = 0.1;
/// The watchdog timeout configured for the watchdog check, ms (the rest of the
/// self-test runs with the experiments' 500 ms).
pub const SELFTEST_WATCHDOG_MS: u32 = 50;
/// How late the watchdog's expiry may be reported after its timeout, ms.
pub const WATCHDOG_SLACK_MS: u64 = 5;
/// Speed below which the wheel counts as at rest, rad/s.
pub const REST_SPEED_RAD_S: f64 = 0.5;
/// Longest time from an emergency stop at [`CLOSED_LOOP_SPEED_RAD_S`] to rest, s:
/// with the bridge off the flywheel coasts against its friction (the mock's bench,
/// 4 mN m of Coulomb friction on 3.42e-5 kg m^2, stops it in about 0.6 s); longer
/// means the bridge still drives the motor.
pub const ESTOP_REST_LIMIT_S: f64 = 2.0;

/// How the self-test runs.
#[derive(Debug, Clone, PartialEq)]
pub struct SelftestOptions {
    /// The controller to configure for the closed-loop checks.
    pub controller: ControllerSpec,
}

impl Default for SelftestOptions {
    fn default() -> Self {
        Self {
            controller: ControllerSpec::DEFAULT,
        }
    }
}

/// Why the self-test could not run to a report.
#[derive(Debug, thiserror::Error)]
pub enum SelftestError {
    /// The link failed under a check.
    #[error("link to the device failed during the self-test: {0}")]
    Session(#[from] SessionError),
    /// The recording could not be written.
    #[error(transparent)]
    Recorder(#[from] RecorderError),
    /// No controller could be designed for the device.
    #[error("cannot configure the controller: {0}")]
    Config(#[from] ConfigError),
    /// The shutdown signal arrived; the motor was stopped.
    #[error("self-test interrupted")]
    Interrupted,
}

/// The report of a self-test whose handshake failed: the handshake (or, when only
/// the fingerprint differs, the fingerprint) failed with the cause, the rest skipped.
pub fn handshake_failed(error: &SessionError) -> Report {
    let mut checks = Vec::new();
    match error {
        SessionError::VersionMismatch {
            device_version,
            device_fingerprint,
            host_version,
            host_fingerprint,
        } if *device_version == Some(*host_version) => {
            checks.push(Check::pass(
                "handshake",
                format!("protocol version {host_version}"),
            ));
            let device =
                device_fingerprint.map_or_else(|| "unknown".to_string(), |f| format!("{f:#010x}"));
            checks.push(Check::fail(
                "fingerprint",
                format!("device {device}, host {host_fingerprint:#010x}"),
                "firmware and host built from different message definitions",
                "flash the firmware built from this host's release",
            ));
        }
        SessionError::VersionMismatch {
            device_version,
            host_version,
            ..
        } => checks.push(Check::fail(
            "handshake",
            match device_version {
                Some(v) => format!("device speaks protocol version {v}, host {host_version}"),
                None => format!("the device refused protocol version {host_version}"),
            },
            "firmware and host from different releases",
            "flash the firmware built from this host's release",
        )),
        other => checks.push(Check::fail(
            "handshake",
            other.to_string(),
            "no device answered the Hello: wrong port, cable, or the board not running the \
             hopbench firmware",
            "check `hopbench devices`, the USB cable, and reflash the board",
        )),
    }
    Report::new(checks, "the handshake failed")
}

/// The session, the recorder and everything received, for the steps.
struct Bench<'a> {
    session: &'a mut Session,
    recorder: &'a mut Recorder,
    samples: Vec<Sample>,
    events: Vec<Event>,
    gaps: SampleGaps,
    shutdown: &'a CancellationToken,
}

impl Bench<'_> {
    /// The next telemetry or event, recorded and kept.
    async fn next(&mut self) -> Result<(), SelftestError> {
        if self.shutdown.is_cancelled() {
            let _ = self.session.command(HostMessage::Stop).await;
            return Err(SelftestError::Interrupted);
        }
        match self.session.next_message().await? {
            DeviceMessage::Telemetry(batch) => {
                for s in &batch.samples {
                    self.gaps.observe(s.index);
                    self.recorder.telemetry(s)?;
                    self.samples.push(*s);
                }
            }
            DeviceMessage::Event(e) => {
                self.recorder.event(&EventRecord::from(&e))?;
                self.events.push(e);
            }
            _ => {}
        }
        Ok(())
    }

    /// Receives for `s` seconds of device time.
    async fn run_for(&mut self, s: f64) -> Result<(), SelftestError> {
        let until = self.session.device_time_us() + (s * 1e6) as u64;
        while self.session.device_time_us() < until {
            self.next().await?;
        }
        Ok(())
    }

    /// Receives until the device enters one of `phases` (by its phase events) or `s`
    /// seconds of device time passed; the phase entered, if any.
    async fn run_until(
        &mut self,
        phases: &[Phase],
        s: f64,
    ) -> Result<Option<Phase>, SelftestError> {
        let until = self.session.device_time_us() + (s * 1e6) as u64;
        let mut seen = self.events.len();
        loop {
            let entered = self.events[seen..].iter().find_map(|x| match x.kind {
                EventKind::PhaseChange { to, .. } if phases.contains(&to) => Some(to),
                _ => None,
            });
            if entered.is_some() {
                return Ok(entered);
            }
            if self.session.device_time_us() >= until {
                return Ok(None);
            }
            seen = self.events.len();
            self.next().await?;
        }
    }

    /// Sends a command; a refusal is an error of the session.
    async fn command(&mut self, msg: HostMessage) -> Result<(), SelftestError> {
        self.session.command_attempts(msg, 1).await?;
        Ok(())
    }

    fn faults_since(&self, event: usize) -> Vec<(FaultCode, f32)> {
        self.events[event..]
            .iter()
            .filter_map(|e| match e.kind {
                EventKind::Fault { code, value } => Some((code, value)),
                _ => None,
            })
            .collect()
    }
}

fn mean(xs: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, n) = xs.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| sum / n as f64)
}

/// Runs the self-test on `session` (just connected), recording to `recorder`.
/// Returns the report whatever the checks found; an error only when the link, the
/// recording or the shutdown ended it.
pub async fn run(
    session: &mut Session,
    params: &Params,
    options: &SelftestOptions,
    recorder: &mut Recorder,
    shutdown: &CancellationToken,
) -> Result<Report, SelftestError> {
    let info = session.info().clone();
    let ts = f64::from(info.sample_time_us) * 1e-6;
    let base = Config {
        telemetry_decimation: 1,
        ..device_config(params, &options.controller, &info.facts(), 1)?
    };
    session.ensure_idle(Duration::from_secs(10)).await?;
    session.configure(base).await?;
    session.discard_pending();
    recorder.set_epoch(session.epoch_ns());
    let start_us = session.device_time_us();
    let profile = SpinUpProfile::DEFAULT;
    recorder.experiment(
        &ExperimentRecord::Start(ExperimentStart {
            id: "selftest".into(),
            epoch_ns: session.epoch_ns(),
            omega_target_rad_s: CLOSED_LOOP_SPEED_RAD_S,
            brake_time_s: None,
            planned_brake_time_s: None,
            ramp_rad_s2: STEP_RAMP_RAD_S2,
            settle_tolerance_rad_s: profile.settle_tolerance_rad_s,
            hold_s: SETTLE_HOLD_S,
            decimation: 1,
            sample_time_s: ts,
            slope_deg: None,
            target_m: None,
        }),
        start_us,
    )?;
    let mut b = Bench {
        session,
        recorder,
        samples: Vec::new(),
        events: Vec::new(),
        gaps: SampleGaps::new(1),
        shutdown,
    };
    let mut checks = vec![
        Check::pass(
            "handshake",
            format!(
                "protocol version {PROTOCOL_VERSION}, firmware {} ({})",
                info.firmware_version, info.build_id
            ),
        ),
        Check::pass("fingerprint", format!("{SCHEMA_FINGERPRINT:#010x}")),
    ];
    let stopped = sequence(&mut b, params, options, &base, ts, &mut checks).await?;
    // Leave the device at rest in Idle, with the experiments' configuration.
    b.session.set_quiet(false);
    let _ = b.session.command(HostMessage::Stop).await;
    b.session.ensure_idle(Duration::from_secs(10)).await?;
    b.session
        .configure(device_config(
            params,
            &options.controller,
            &info.facts(),
            1,
        )?)
        .await?;
    // The identification last, the device at rest: the link is not read meanwhile.
    match stopped {
        Stopped::Early(why) => Ok(Report::new(checks, why)),
        Stopped::Never { motor_at } => {
            let motor = check_motor(&b.samples, ts, params, &options.controller);
            checks.insert(motor_at, motor);
            Ok(Report::new(checks, ""))
        }
    }
}

/// A spin-up ramp fast enough to be a step (the reference reaches the closed-loop
/// speed within one tick).
const STEP_RAMP_RAD_S2: f64 = 1e6;

/// How the sequence ended.
enum Stopped {
    /// Early, for this reason.
    Early(&'static str),
    /// After every step; the motor-parameter check goes in at this index.
    Never {
        /// Where the motor-parameter check goes in the report.
        motor_at: usize,
    },
}

/// The steps, up to the identification.
async fn sequence(
    b: &mut Bench<'_>,
    params: &Params,
    options: &SelftestOptions,
    base: &Config,
    ts: f64,
    checks: &mut Vec<Check>,
) -> Result<Stopped, SelftestError> {
    // 1. The link: a burst at the full rate (also the offset's window) and pings.
    let n0 = b.samples.len();
    b.gaps = SampleGaps::new(1);
    b.run_for(OFFSET_WINDOW_S).await?;
    let rest: Vec<Sample> = b.samples[n0..].to_vec();
    let burst = check_burst(
        &b.gaps,
        rest.len(),
        u64::from(b.session.counters().rejected()),
    );
    let burst_failed = burst.status == Status::Fail;
    checks.push(burst);
    let mut trips = Vec::with_capacity(ROUND_TRIPS);
    for _ in 0..ROUND_TRIPS {
        let t = Instant::now();
        b.session.status().await?;
        trips.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let rtt = check_round_trip(&mut trips);
    let rtt_failed = rtt.status == Status::Fail;
    checks.push(rtt);
    if burst_failed || rtt_failed {
        return Ok(Stopped::Early(
            "the link is not sound: every later check reads its telemetry",
        ));
    }

    // 2. The current sensor at rest.
    let offset_a = mean(rest.iter().map(|s| s.current_a as f64)).unwrap_or(0.0);
    let offset = check_offset(offset_a);
    let offset_failed = offset.status == Status::Fail;
    checks.push(offset);
    if offset_failed {
        return Ok(Stopped::Early(
            "the current sensor's zero is off: the current's sign and every later check read it",
        ));
    }

    // 2 and 3. The open-loop pulse: the current's sign, the direction, the figure.
    let (n1, e1) = (b.samples.len(), b.events.len());
    b.command(HostMessage::OpenLoop(OpenLoop {
        voltage_v: PULSE_V,
        duration_ms: PULSE_MS,
    }))
    .await?;
    let pulse_s = f64::from(PULSE_MS) * 1e-3;
    let ended = b
        .run_until(&[Phase::Idle, Phase::Fault], pulse_s + 0.1)
        .await?
        .is_some();
    let pulse: Vec<Sample> = b.samples[n1..]
        .iter()
        .filter(|s| s.phase == Phase::OpenLoop)
        .copied()
        .collect();
    let trips = b.faults_since(e1);
    let pulse_view = PulseView::of(&pulse, ts, offset_a);
    let (sign, direction) = check_signs(&pulse_view, &trips, ended);
    let signs_failed = sign.status == Status::Fail || direction.status == Status::Fail;
    checks.push(sign);
    checks.push(direction);
    if signs_failed {
        return Ok(Stopped::Early(
            "a sensor or the motor is reversed: closed loop would run away",
        ));
    }
    let cpr = check_counts_per_rev(&pulse_view, &params.motor, params.encoder_counts_per_rev());
    let cpr_failed = cpr.status == Status::Fail;
    checks.push(cpr);
    if cpr_failed {
        return Ok(Stopped::Early(
            "the speed scale is wrong: closed loop would run at another speed than commanded",
        ));
    }
    // Let the wheel coast to rest: the identification sees the coast, the closed
    // loop starts from rest.
    b.run_for(0.3).await?;

    // 4. The motor's parameters: identified at the end, on every sample (the pulse
    // alone leaves L and b loose), reported here.
    let motor_at = checks.len();

    // 5. Closed loop: a step to the closed-loop speed.
    let design_settle = design_settling_s(params, &options.controller, ts, base)?;
    let n2 = b.samples.len();
    let tol = SpinUpProfile::DEFAULT.settle_tolerance_rad_s;
    let spin = HostMessage::SpinUp(SpinUp {
        target_rad_s: CLOSED_LOOP_SPEED_RAD_S as f32,
        ramp_rad_s2: STEP_RAMP_RAD_S2 as f32,
        settle_tolerance_rad_s: tol as f32,
        hold_ms: (SETTLE_HOLD_S * 1e3) as u32,
    });
    b.command(spin.clone()).await?;
    let limit_s = design_settle.map_or(1.0, |d| d * SETTLE_ALLOWANCE);
    // The samples of the lead a mock runs ahead, the limit and the hold after it.
    b.run_for(0.1 + limit_s + SETTLE_HOLD_S).await?;
    let step: Vec<Sample> = b.samples[n2..].to_vec();
    checks.push(check_closed_loop(&step, tol, design_settle, ts));
    b.command(HostMessage::Stop).await?;
    b.run_until(&[Phase::Idle], 2.0).await?;

    // 6. The watchdog: a short one, then a quiet host after a spin-up.
    let short = Config {
        watchdog_timeout_ms: SELFTEST_WATCHDOG_MS,
        ..*base
    };
    b.session.configure(short).await?;
    let e3 = b.events.len();
    b.session.set_quiet(true);
    b.command(spin.clone()).await?;
    let timeout_s = f64::from(SELFTEST_WATCHDOG_MS) * 1e-3;
    b.run_until(&[Phase::Stopping], 4.0 * timeout_s).await?;
    b.session.set_quiet(false);
    checks.push(check_watchdog(&b.events[e3..], ts));
    b.run_until(&[Phase::Idle], 2.0).await?;
    b.session.configure(*base).await?;

    // 7. The emergency stop from the closed-loop speed.
    b.command(spin).await?;
    b.run_for(limit_s).await?;
    let n4 = b.samples.len();
    b.command(HostMessage::EmergencyStop).await?;
    let mut at_rest = false;
    let stop_us = b.session.device_time_us();
    while !at_rest && b.session.device_time_us() < stop_us + (ESTOP_REST_LIMIT_S * 2e6) as u64 {
        b.next().await?;
        at_rest = b.samples[n4..]
            .iter()
            .any(|s| s.phase == Phase::Fault && (s.speed_rad_s as f64).abs() < REST_SPEED_RAD_S);
    }
    checks.push(check_estop(&b.samples[n4..]));
    Ok(Stopped::Never { motor_at })
}

fn check_burst(gaps: &SampleGaps, samples: usize, rejected: u64) -> Check {
    let detail = format!(
        "{samples} samples at the full rate over {:.0} ms, {} lost, {rejected} frames rejected",
        OFFSET_WINDOW_S * 1e3,
        gaps.lost
    );
    if gaps.lost == 0 && rejected == 0 && samples > 0 {
        Check::pass("telemetry_burst", detail)
    } else {
        Check::fail(
            "telemetry_burst",
            detail,
            "the link loses data at the full telemetry rate: a poor cable, a USB hub, or a \
             host too busy to read",
            "use a short cable straight into the host and close what keeps it busy",
        )
    }
}

fn check_round_trip(trips_ms: &mut [f64]) -> Check {
    trips_ms.sort_by(f64::total_cmp);
    let median = trips_ms[trips_ms.len() / 2];
    let worst = trips_ms[trips_ms.len() - 1];
    let detail = format!(
        "median {median:.2} ms, worst {worst:.2} ms over {} status requests",
        trips_ms.len()
    );
    if median <= ROUND_TRIP_LIMIT_MS {
        Check::pass("round_trip", detail)
    } else {
        Check::fail(
            "round_trip",
            detail,
            format!(
                "replies take more than {ROUND_TRIP_LIMIT_MS} ms: a hub or a driver holding \
                 data back"
            ),
            "connect the board straight to the host",
        )
    }
}

fn check_offset(offset_a: f64) -> Check {
    let detail = format!(
        "{:+.4} A with the bridge off (limit ±{OFFSET_LIMIT_A} A)",
        offset_a
    );
    if offset_a.abs() <= OFFSET_LIMIT_A {
        Check::pass("current_offset", detail)
    } else {
        Check::fail(
            "current_offset",
            detail,
            "the current sensor's zero is off: its offset was calibrated with current \
             flowing, or the ACS712's supply or divider is wrong",
            "restart the board with the wheel at rest (it averages the zero at start), then \
             check the ACS712's 5 V supply and the divider to the ADC",
        )
    }
}

/// What the pulse showed: its first current and its last speed, and the back-emf.
#[derive(Debug, Clone, Copy, PartialEq)]
struct PulseView {
    /// Samples of the pulse.
    samples: usize,
    /// Mean current over its first [`CURRENT_SIGN_WINDOW_S`], offset removed, A.
    first_current_a: f64,
    /// The measured speed of largest magnitude, with its sign, rad/s.
    peak_speed_rad_s: f64,
    /// Mean measured speed over its last [`EMF_WINDOW_S`], rad/s.
    last_speed_rad_s: f64,
    /// Mean current over the same window, offset removed, A.
    last_current_a: f64,
    /// Mean voltage over the same window, V.
    last_voltage_v: f64,
}

impl PulseView {
    fn of(pulse: &[Sample], ts: f64, offset_a: f64) -> PulseView {
        let first = ((CURRENT_SIGN_WINDOW_S / ts).round() as usize).min(pulse.len());
        let last = ((EMF_WINDOW_S / ts).round() as usize).min(pulse.len());
        let tail = &pulse[pulse.len() - last..];
        let m = |xs: &[Sample], f: fn(&Sample) -> f32| {
            mean(xs.iter().map(|s| f(s) as f64)).unwrap_or(0.0)
        };
        PulseView {
            samples: pulse.len(),
            first_current_a: m(&pulse[..first], |s| s.current_a) - offset_a,
            peak_speed_rad_s: pulse
                .iter()
                .map(|s| s.speed_rad_s as f64)
                .max_by(|a, b| a.abs().total_cmp(&b.abs()))
                .unwrap_or(0.0),
            last_speed_rad_s: m(tail, |s| s.speed_rad_s),
            last_current_a: m(tail, |s| s.current_a) - offset_a,
            last_voltage_v: m(tail, |s| s.voltage_v),
        }
    }
}

/// The current-sign and direction checks, from the pulse and the faults it tripped.
fn check_signs(p: &PulseView, trips: &[(FaultCode, f32)], ended: bool) -> (Check, Check) {
    let tripped = trips.first().map(|(c, _)| *c);
    let trip_note = match tripped {
        Some(FaultCode::ReverseMotion) => {
            " (the device's reverse-motion trip ended the pulse, as it should)".to_string()
        }
        Some(code) => format!(" (the pulse tripped {})", code.name()),
        None => String::new(),
    };
    let sign_detail = format!(
        "{:+.3} A over the first {:.0} ms of a {PULSE_V} V pulse",
        p.first_current_a,
        CURRENT_SIGN_WINDOW_S * 1e3
    );
    let dir_detail = format!(
        "{:+.1} rad/s at most under the pulse{trip_note}",
        p.peak_speed_rad_s
    );
    if p.samples == 0 || !ended {
        let why = format!(
            "the pulse {}",
            if p.samples == 0 {
                "sent no telemetry"
            } else {
                "did not end by itself"
            }
        );
        let f = |name| {
            Check::fail(
                name,
                why.clone(),
                "the device did not run the open-loop pulse as documented",
                "flash firmware of this host's release",
            )
        };
        return (f("current_sign"), f("direction"));
    }
    let current_seen = p.first_current_a.abs() >= MIN_PULSE_CURRENT_A;
    let moved = p.peak_speed_rad_s.abs() >= MIN_PULSE_SPEED_RAD_S;
    if let Some(code) = tripped.filter(|c| *c != FaultCode::ReverseMotion) {
        let f = |name, detail: &str| {
            Check::fail(
                name,
                detail.to_string(),
                format!("a {PULSE_V} V pulse tripped {}", code.name()),
                "check the motor and the bridge for a short (overcurrent) or a seized wheel",
            )
        };
        return (f("current_sign", &sign_detail), f("direction", &dir_detail));
    }
    if !current_seen {
        let cause = if moved {
            "the wheel turned but the current sensor reads nothing: sensor unpowered or \
             not on the motor's lead"
        } else {
            "no current and no motion: the motor is not connected or the bridge is not \
             enabled"
        };
        let fix = "check the motor's leads, the bridge's enable pins and the ACS712's wiring";
        return (
            Check::fail("current_sign", sign_detail, cause, fix),
            Check::skipped("direction", "no current: the pulse did not drive the motor"),
        );
    }
    if !moved {
        return (
            Check::pass("current_sign", sign_detail),
            Check::fail(
                "direction",
                dir_detail,
                "current flows but the speed estimate stays at zero: the encoder is not \
                 connected or unpowered, or the wheel is blocked",
                "check the encoder's supply and its A and B wires, and that the wheel turns \
                 freely",
            ),
        );
    }
    let current_back = p.first_current_a < 0.0;
    let speed_back = p.peak_speed_rad_s < 0.0;
    let sign_pass = Check::pass("current_sign", sign_detail.clone());
    let dir_pass = Check::pass("direction", dir_detail.clone());
    match (current_back, speed_back) {
        (false, false) => (sign_pass, dir_pass),
        (false, true) => (
            sign_pass,
            Check::fail(
                "direction",
                dir_detail,
                "encoder channels A and B swapped: the wheel turns forward (the current \
                 agrees with the voltage) but the count runs backwards",
                "swap the encoder's A and B wires (D0 and D1)",
            ),
        ),
        (true, false) => (
            Check::fail(
                "current_sign",
                sign_detail,
                "current sensor reversed: the wheel turns the way the voltage says but the \
                 current reads negative",
                "turn the ACS712 round on the motor lead (swap IP+ and IP-)",
            ),
            dir_pass,
        ),
        (true, true) => {
            let cause = "motor leads swapped: the wheel turns backwards under a forward \
                         voltage and the current sensor on its lead reads it negative";
            let fix = "swap the motor's two leads at the bridge's outputs (M+ and M-)";
            (
                Check::fail("current_sign", sign_detail, cause, fix),
                Check::fail("direction", dir_detail, cause, fix),
            )
        }
    }
}

/// The counts-per-revolution check: measured speed against the back-emf speed.
fn check_counts_per_rev(p: &PulseView, motor: &MotorParams, figure: u32) -> Check {
    let emf_speed =
        (p.last_voltage_v - motor.resistance_ohm * p.last_current_a) / motor.emf_constant_v_s_rad;
    let ratio = p.last_speed_rad_s / emf_speed;
    let counts = f64::from(figure) * ratio;
    let detail = format!(
        "measured {:.1} rad/s, back-emf {:.1} rad/s (ratio {ratio:.3}): about {counts:.0} \
         counts per revolution, the robot file's figure {figure}",
        p.last_speed_rad_s, emf_speed
    );
    if emf_speed > 0.0 && (ratio - 1.0).abs() <= CPR_TOLERANCE {
        Check::pass("counts_per_rev", detail)
    } else {
        let likely = (counts / 4.0).round().max(1.0) * 4.0;
        Check::fail(
            "counts_per_rev",
            detail,
            format!(
                "the encoder counts about {likely:.0} per revolution, not the {figure} the \
                 speed estimate is built on: a wrong line count or quadrature factor"
            ),
            format!(
                "set `encoder_counts_per_rev` in the robot file's [bench] table (and the \
                 board's MKR1000_COUNTS_PER_REV) to the encoder's figure, about {likely:.0}"
            ),
        )
    }
}

/// The controller's gains for `motor` in place of the robot file's.
fn gains_for(
    params: &Params,
    motor: MotorParams,
    controller: &ControllerSpec,
    ts: f64,
) -> Option<[f64; 3]> {
    let mut p = params.clone();
    p.motor = motor;
    controller_gains(&p, controller, ts)
        .ok()
        .map(|g| [g.k1, g.k2, g.g])
}

/// The motor-parameter check: identification on the samples so far.
fn check_motor(samples: &[Sample], ts: f64, params: &Params, controller: &ControllerSpec) -> Check {
    let records: Vec<TelemetryRecord> = samples
        .iter()
        .map(|s| TelemetryRecord {
            index: s.index,
            time_us: s.time_us,
            speed_rad_s: s.speed_rad_s,
            current_a: s.current_a,
            voltage_v: s.voltage_v,
            reference_rad_s: s.reference_rad_s,
            phase: s.phase,
        })
        .collect();
    let fit = Series::from_records("selftest", records, Some(ts)).and_then(|series| {
        let data = Dataset {
            series: vec![series],
        }
        .with_current_limit(params.bench.supply_current_limit_a);
        identify::identify(
            &data,
            &identify::Options {
                fixed: Fixed::none(),
                fallback: params.motor,
                extras: vec![Extra::Coulomb, Extra::CurrentOffset],
            },
        )
    });
    let id = match fit {
        Ok(id) => id,
        Err(e) => {
            return Check::fail(
                "motor_parameters",
                format!("the identification failed: {e}"),
                "the pulse did not excite the motor enough to identify it",
                "run `hopbench identify` on a brake recording instead",
            )
        }
    };
    let Some(base) = gains_for(params, params.motor, controller, ts) else {
        return Check::skipped(
            "motor_parameters",
            "no controller could be designed on the robot file's motor",
        );
    };
    let mut parts = Vec::new();
    let mut named = Vec::new();
    let mut undetermined = Vec::new();
    for p in Param::ALL {
        let est = id.estimate(p);
        let file = p.get(&params.motor);
        if est.poorly_determined {
            undetermined.push(p.symbol());
            continue;
        }
        if p == Param::L {
            // Reported, not judged: with L/R near the sample time the current
            // settles within a sample or two and the fit biases L (the healthy
            // mock's comes out 15 to 25 % high).
            parts.push(format!("L {:.3}x (not judged)", est.value / file));
            continue;
        }
        let rel = est.value / file;
        parts.push(format!("{} {:.3}x", p.symbol(), rel));
        let mut m = params.motor;
        p.set(&mut m, est.value);
        let moved = gains_for(params, m, controller, ts).map(|g| {
            g.iter()
                .zip(base)
                .map(|(a, b)| ((a - b) / b).abs())
                .fold(0.0, f64::max)
        });
        let differs = est.ci95.is_none_or(|[lo, hi]| file < lo || file > hi);
        if let Some(moved) = moved.filter(|m| *m > GAIN_CHANGE_LIMIT && differs) {
            named.push(format!(
                "{} = {:.4e} {} is {:.2}x the robot file's {:.4e} (moves a gain by {:.0} %)",
                p.symbol(),
                est.value,
                p.unit(),
                rel,
                file,
                moved * 100.0
            ));
        }
    }
    let mut detail = format!("identified against the robot file: {}", parts.join(", "));
    if !undetermined.is_empty() {
        detail.push_str(&format!(
            "; not determined by the pulse: {}",
            undetermined.join(", ")
        ));
    }
    if named.is_empty() {
        Check::pass("motor_parameters", detail)
    } else {
        Check::fail(
            "motor_parameters",
            detail,
            format!(
                "the motor differs from its robot file where it changes the controller's \
                 gains: {}",
                named.join("; ")
            ),
            "identify the motor (`hopbench identify` on this self-test's recording or a \
             brake's, `--out robot.toml`) and run with `--robot robot.toml`",
        )
    }
}

/// The design's 2 % settling time of a step to the closed-loop speed, s.
fn design_settling_s(
    params: &Params,
    controller: &ControllerSpec,
    ts: f64,
    config: &Config,
) -> Result<Option<f64>, SelftestError> {
    let motor = MotorModel::new(params.motor);
    let d = motor
        .discretize(ts)
        .map_err(|e| SelftestError::Config(ConfigError::Motor(e)))?;
    let plant = DesignPlant {
        phi: d.phi,
        gamma: d.gamma,
        ts,
        continuous: Some(motor.continuous()),
    };
    let sim = SimSpec {
        step_rad_s: CLOSED_LOOP_SPEED_RAD_S,
        supply_v: f64::from(config.max_voltage_v),
        duration_s: 2.0,
    };
    let settling = match *controller {
        ControllerSpec::Design {
            settling_time_s,
            overshoot_pct,
        } => {
            let poles = PoleSpec::Response {
                settling_s: settling_time_s,
                overshoot_pct,
            };
            design(&plant, &poles, &sim)
                .map_err(|e| SelftestError::Config(ConfigError::Design(e)))?
                .settling_time_s
        }
        ControllerSpec::Integral {
            settling_time_s,
            overshoot_pct,
        } => {
            let poles = PoleSpec::Response {
                settling_s: settling_time_s,
                overshoot_pct,
            };
            design_integral(&plant, &poles, &sim)
                .map_err(|e| SelftestError::Config(ConfigError::Design(e)))?
                .settling_time_s
        }
        ControllerSpec::Paper => {
            let g = PAPER_GAINS;
            let k = nalgebra::RowVector2::new(g.k1, g.k2);
            simulate_step(&plant, &k, g.g, &sim)
                .map_err(|e| SelftestError::Config(ConfigError::Design(e)))?
                .settling_time_s
        }
        ControllerSpec::Gains { k1, k2, g, ki } => {
            let k = nalgebra::RowVector2::new(k1, k2);
            simulate_step_integral(&plant, &k, g, ki, &sim)
                .map_err(|e| SelftestError::Config(ConfigError::Design(e)))?
                .settling_time_s
        }
    };
    Ok(settling)
}

/// The closed-loop check: when the step's speed last left the tolerance.
fn check_closed_loop(step: &[Sample], tol: f64, design_s: Option<f64>, ts: f64) -> Check {
    // The step starts at the first sample out of Idle (a mock running ahead of the
    // host sends samples from before the command took effect).
    let Some(start) = step.iter().position(|s| s.phase != Phase::Idle) else {
        return Check::fail(
            "closed_loop",
            "no telemetry of the step",
            "the device did not start the spin-up",
            "check the device's status (`hopbench status`)",
        );
    };
    let step = &step[start..];
    let t0 = step[0].time_us;
    let target = CLOSED_LOOP_SPEED_RAD_S;
    // The speed averaged over SMOOTH_S: the estimator's counts and the current
    // noise's effect on the voltage filtered, the step's dynamics kept.
    let n = ((SMOOTH_S / ts).round() as usize).max(1);
    let smooth: Vec<(u64, f64)> = step
        .windows(n.min(step.len()))
        .map(|w| {
            let m = mean(w.iter().map(|s| s.speed_rad_s as f64)).unwrap_or(0.0);
            (w[w.len() - 1].time_us, m)
        })
        .collect();
    let t_end = step[step.len() - 1].time_us;
    let hold_us = (SETTLE_HOLD_S * 1e6) as u64;
    let final_speed = mean(
        step.iter()
            .filter(|s| s.time_us + hold_us >= t_end)
            .map(|s| s.speed_rad_s as f64),
    )
    .unwrap_or(0.0);
    // Settled: the first time within the tolerance of the final speed; from then on
    // within STAY_BAND times the tolerance (the friction the design leaves out makes
    // the speed drift by about the tolerance).
    let entered = smooth
        .iter()
        .position(|(_, w)| (w - final_speed).abs() <= tol);
    let settled_s = entered.map_or(f64::INFINITY, |k| (smooth[k].0 - t0) as f64 * 1e-6);
    let worst_after = entered.map_or(f64::INFINITY, |k| {
        smooth[k..]
            .iter()
            .map(|(_, w)| (w - final_speed).abs())
            .fold(0.0, f64::max)
    });
    let stays = worst_after <= STAY_BAND * tol;
    let span_s = (t_end - t0) as f64 * 1e-6;
    let error = (final_speed - target) / target;
    let Some(design_s) = design_s else {
        return Check::skipped(
            "closed_loop",
            "the controller's design never settles a step: no settling time to hold it to",
        );
    };
    let limit = design_s * SETTLE_ALLOWANCE;
    let detail = format!(
        "step to {target:.0} rad/s: within ±{tol} rad/s of its final {final_speed:.1} rad/s \
         ({:+.1} %) after {:.0} ms (design {:.0} ms, limit {:.0} ms), then at most {:.1} \
         rad/s off it",
        error * 100.0,
        settled_s * 1e3,
        design_s * 1e3,
        limit * 1e3,
        worst_after
    );
    if settled_s <= limit
        && stays
        && span_s - settled_s >= SETTLE_HOLD_S
        && error.abs() <= STEADY_ERROR_LIMIT
    {
        Check::pass("closed_loop", detail)
    } else {
        Check::fail(
            "closed_loop",
            detail,
            "the loop does not settle as designed: gains designed on a motor other than this \
             one, or a supply below the robot file's",
            "identify the motor and redesign on it (`hopbench identify --out robot.toml`, \
             `--robot robot.toml`), and check the supply voltage",
        )
    }
}

/// The watchdog check: the expiry's time after the spin-up's start, and the stop.
fn check_watchdog(events: &[Event], ts: f64) -> Check {
    let started = events.iter().find(|e| {
        matches!(
            e.kind,
            EventKind::PhaseChange {
                to: Phase::SpinUp,
                ..
            }
        )
    });
    let expired = events
        .iter()
        .find(|e| matches!(e.kind, EventKind::WatchdogExpired));
    let stopping = events.iter().any(|e| {
        matches!(
            e.kind,
            EventKind::PhaseChange {
                to: Phase::Stopping,
                ..
            }
        )
    });
    let timeout_us = u64::from(SELFTEST_WATCHDOG_MS) * 1000;
    let tick_us = (ts * 1e6) as u64;
    match (started, expired) {
        (Some(s), Some(x)) => {
            let after_us = x.time_us.saturating_sub(s.time_us);
            let detail = format!(
                "expired {:.1} ms after the host fell silent (timeout {SELFTEST_WATCHDOG_MS} \
                 ms){}",
                after_us as f64 * 1e-3,
                if stopping {
                    ", controlled stop"
                } else {
                    ", but no controlled stop"
                }
            );
            let in_time = after_us + tick_us >= timeout_us
                && after_us <= timeout_us + WATCHDOG_SLACK_MS * 1000;
            if in_time && stopping {
                Check::pass("watchdog", detail)
            } else {
                Check::fail(
                    "watchdog",
                    detail,
                    "the device's watchdog does not keep its configured timeout",
                    "flash firmware of this host's release",
                )
            }
        }
        (None, _) => Check::fail(
            "watchdog",
            "the spin-up did not start",
            "the device refused to spin up",
            "check the device's status (`hopbench status`)",
        ),
        (Some(_), None) => Check::fail(
            "watchdog",
            format!(
                "no expiry within {} ms of silence",
                4 * SELFTEST_WATCHDOG_MS
            ),
            "the device's watchdog did not trip when the host went quiet",
            "flash firmware of this host's release; never run experiments without it",
        ),
    }
}

/// The emergency-stop check: from the stop to the wheel at rest.
fn check_estop(after: &[Sample]) -> Check {
    let Some(stop) = after.iter().find(|s| s.phase == Phase::Fault) else {
        return Check::fail(
            "emergency_stop",
            "the device did not enter Fault",
            "the device ignored the emergency stop",
            "flash firmware of this host's release; do not run it until this passes",
        );
    };
    let rest = after
        .iter()
        .find(|s| s.time_us >= stop.time_us && (s.speed_rad_s as f64).abs() < REST_SPEED_RAD_S);
    match rest {
        Some(r) => {
            let t = (r.time_us - stop.time_us) as f64 * 1e-6;
            let detail = format!(
                "at rest {:.0} ms after the stop from {:.1} rad/s (limit {:.0} ms)",
                t * 1e3,
                stop.speed_rad_s,
                ESTOP_REST_LIMIT_S * 1e3
            );
            if t <= ESTOP_REST_LIMIT_S {
                Check::pass("emergency_stop", detail)
            } else {
                estop_slow(detail)
            }
        }
        None => estop_slow(format!(
            "still turning {:.0} ms after the stop",
            ESTOP_REST_LIMIT_S * 2e3
        )),
    }
}

fn estop_slow(detail: String) -> Check {
    Check::fail(
        "emergency_stop",
        detail,
        "the wheel does not come to rest in time after the outputs went off: the bridge \
         still drives the motor (its enable pins), or a wheel with far less friction than \
         the bench's",
        "check the bridge's enable wiring (R_EN, L_EN) before anything else",
    )
}

#[cfg(test)]
mod tests;
