//! One braking experiment: spin up, hold, brake, stop; recorded and measured.
//!
//! [`run_experiment`] is the library entry point that `hopbench brake` and the
//! campaign runner call. It records every message of the experiment and measures
//! the reached speed `omega_f` and the braking time with the recording's own
//! measurement ([`hopbench_recording::measurement`], the one replay uses, fed the
//! same samples as they are recorded), so `hopbench brake` and `hopbench replay`
//! print the same figures for one file; it also reports the peak current and link
//! statistics. Every deadline is in device time, from the telemetry, so a mock
//! running flat out or a slow host cannot make it misfire.
//!
//! An experiment that cannot run to its end (a Nack, a device fault, the watchdog,
//! the link lost, a shutdown request) ends as `aborted` with the reason; everything
//! received up to then is in the file. Only a failing recorder is an error.
use std::time::Duration;

use hopbench_protocol::{Brake, DeviceMessage, EventKind, HostMessage, Phase, Sample, SpinUp};
use serde::Serialize;
use tokio_util::sync::CancellationToken;

pub use hopbench_model::experiment::{BrakeMode, ExperimentSpec, SpecError};

use crate::link::session::{SampleGaps, Session, SessionError};
use hopbench_firmware::profile::{validate_brake, validate_spin_up, TARGET_TRIP_MARGIN};
use hopbench_recording::measurement::{ExperimentAccumulator, Tracking};
use hopbench_recording::telemetry_json::ReplaySample;
use hopbench_recording::writer::{Recorder, RecorderError};
use hopbench_recording::{
    EventKindRecord, EventRecord, ExperimentEnd, ExperimentRecord, ExperimentStart, LinkRecord,
    Outcome,
};

/// Device time between two `/link` records, µs.
const LINK_PERIOD_US: u64 = 500_000;

/// What came out of one experiment.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExperimentOutcome {
    /// The spec's id.
    pub id: String,
    /// `completed` or `aborted`.
    pub outcome: Outcome,
    /// Why it was aborted.
    pub reason: Option<String>,
    /// Whether the device reported the speed settled before the brake.
    pub settled: bool,
    /// Whether the brake fired on the settle timeout (recorded as a
    /// `settle_timeout` event): the speed had not stayed within the tolerance for
    /// the hold time.
    pub settle_timeout: bool,
    /// Speed reached before braking (the speed of the first Brake sample, as
    /// [`hopbench_recording::measurement`] measures it), rad/s.
    pub omega_f_rad_s: Option<f64>,
    /// Measured braking time, s ([`hopbench_recording::measurement`]).
    pub braking_time_s: Option<f64>,
    /// How the speed followed the brake's reference ramp (none for maximum effort
    /// or when not measured).
    pub tracking: Option<Tracking>,
    /// The braking time planned, s, when there is one.
    pub planned_brake_time_s: Option<f64>,
    /// Measured over planned braking time, minus one.
    pub brake_time_vs_plan: Option<f64>,
    /// Why omega_f and the braking time could not be measured, when they could not
    /// (the measurement's own reason: samples lost in the brake window, no stop, ...).
    pub not_measured: Option<String>,
    /// Largest current magnitude over the experiment, A.
    pub peak_current_a: f64,
    /// Samples recorded.
    pub samples: u64,
    /// Samples missing by their indices.
    pub samples_lost: u64,
    /// Device time the experiment took, s.
    pub duration_s: f64,
    /// Host-side link counters at the end (since the session began).
    pub host_link: LinkRecord,
    /// Device-side link counters at the end, if they could be read.
    pub device_link: Option<LinkRecord>,
}

/// Why an experiment could not be run or recorded.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    /// The spec has an unusable number; nothing was sent.
    #[error(transparent)]
    BadSpec(#[from] SpecError),
    /// The session has no configuration to run with.
    #[error("the session is not configured: send a Configure first")]
    NotConfigured,
    /// Writing the recording failed.
    #[error(transparent)]
    Recorder(#[from] RecorderError),
}

/// Where the experiment is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stage {
    SpinningUp,
    Braking,
    Stopping,
}

/// Why the loop ended early.
enum Abort {
    Reason(String),
    Link(SessionError),
}

/// Measurements and bookkeeping while the experiment runs.
struct Run<'a> {
    spec: &'a ExperimentSpec,
    recorder: &'a mut Recorder,
    gaps: SampleGaps,
    peak_current: f64,
    measure: ExperimentAccumulator,
    brake_start_us: Option<u64>,
    phase: Phase,
    left_idle: bool,
    settled: bool,
    settle_timeout: bool,
    last_speed: f32,
    fault: Option<String>,
    watchdog: bool,
    start_us: u64,
    last_us: u64,
    last_link_us: u64,
    /// A command whose reply never came (the command or its reply was lost), named in
    /// the reason if the experiment then fails.
    unanswered: Option<SessionError>,
}

impl Run<'_> {
    fn on_sample(&mut self, s: &Sample) -> Result<(), RecorderError> {
        self.recorder.telemetry(s)?;
        self.gaps.observe(s.index);
        self.last_us = self.last_us.max(s.time_us);
        self.peak_current = self.peak_current.max(s.current_a.abs() as f64);
        self.last_speed = s.speed_rad_s;
        self.phase = s.phase;
        if s.phase != Phase::Idle {
            self.left_idle = true;
        }
        if s.phase == Phase::Brake && self.brake_start_us.is_none() {
            self.brake_start_us = Some(s.time_us);
        }
        self.measure.telemetry(&ReplaySample::from(s));
        Ok(())
    }

    fn on_message(&mut self, msg: DeviceMessage, session: &Session) -> Result<(), RecorderError> {
        match msg {
            DeviceMessage::Telemetry(batch) => {
                for s in &batch.samples {
                    self.on_sample(s)?;
                }
                if self.last_us >= self.last_link_us + LINK_PERIOD_US {
                    self.last_link_us = self.last_us;
                    self.recorder.link(&session.link_record(self.last_us))?;
                }
            }
            DeviceMessage::Event(e) => {
                let record = EventRecord::from(&e);
                self.recorder.event(&record)?;
                self.measure.event(&record.kind);
                self.last_us = self.last_us.max(e.time_us);
                match e.kind {
                    EventKind::Settled { .. } => self.settled = true,
                    EventKind::Fault { code, value } => {
                        self.fault
                            .get_or_insert(format!("device fault: {} ({value})", code.name()));
                    }
                    EventKind::WatchdogExpired => self.watchdog = true,
                    EventKind::PhaseChange { to, .. } => {
                        self.phase = to;
                        if to != Phase::Idle {
                            self.left_idle = true;
                        }
                    }
                    EventKind::FaultCleared => {}
                }
            }
            // Replies nobody waits for are not part of the experiment.
            _ => {}
        }
        Ok(())
    }

    fn nack(
        &mut self,
        request: &HostMessage,
        reason: hopbench_protocol::NackReason,
    ) -> Result<(), RecorderError> {
        self.recorder.event(&EventRecord {
            index: 0,
            time_us: self.last_us,
            kind: EventKindRecord::Nack {
                request: request.name().into(),
                reason: reason.name().into(),
            },
        })
    }
}

/// Sends a command once; a Nack is recorded and becomes an abort.
async fn command(
    session: &mut Session,
    run: &mut Run<'_>,
    msg: HostMessage,
) -> Result<Result<(), Abort>, RecorderError> {
    let r = session.command_attempts(msg.clone(), 1).await;
    drain_pending(session, run)?;
    Ok(match r {
        Ok(()) => Ok(()),
        Err(SessionError::Nack { reason, .. }) => {
            run.nack(&msg, reason)?;
            Err(Abort::Reason(format!(
                "device refused {}: {}",
                msg.name(),
                reason.name()
            )))
        }
        Err(e @ SessionError::NoReply { .. }) => {
            // The reply may have been lost while the command took effect; the phase
            // in the telemetry decides, and a failure then names the lost command.
            run.unanswered = Some(e);
            Ok(())
        }
        Err(e) => Err(Abort::Link(e)),
    })
}

/// Sends the Brake. One whose Ack never came is sent again while the device's status
/// still shows Hold (the command was lost, not only its reply), up to the session's
/// attempts; then the experiment ends naming the lost command, every sequence
/// number it was sent with and the reply that never came.
async fn send_brake(
    session: &mut Session,
    run: &mut Run<'_>,
    brake: Brake,
) -> Result<Result<(), Abort>, RecorderError> {
    let msg = HostMessage::Brake(brake);
    let attempts = session.options().attempts.max(1);
    let mut seqs = Vec::new();
    let mut timeout = session.options().reply_timeout;
    for _ in 0..attempts {
        let r = session.command_attempts(msg.clone(), 1).await;
        drain_pending(session, run)?;
        match r {
            Ok(()) => return Ok(Ok(())),
            Err(SessionError::Nack { reason, .. }) => {
                run.nack(&msg, reason)?;
                return Ok(Err(Abort::Reason(format!(
                    "device refused brake: {}",
                    reason.name()
                ))));
            }
            Err(SessionError::NoReply {
                seqs: sent,
                timeout: t,
                ..
            }) => {
                seqs.extend(sent);
                timeout = t;
            }
            Err(e) => return Ok(Err(Abort::Link(e))),
        }
        match session.status().await {
            Ok(st) if st.phase == Phase::Hold => {}
            // It took effect; only its Ack was lost.
            Ok(_) => return Ok(Ok(())),
            Err(e) => return Ok(Err(Abort::Link(e))),
        }
        drain_pending(session, run)?;
    }
    let lost = SessionError::NoReply {
        request: msg.name(),
        attempts: seqs.len() as u32,
        timeout,
        seqs,
        detail: String::new(),
    };
    Ok(Err(Abort::Reason(format!(
        "the brake command was lost: {lost}; the device's status still showed hold"
    ))))
}

/// `reason`, followed by the command whose reply never came, if one did not.
fn with_unanswered(reason: String, run: &Run<'_>) -> String {
    match &run.unanswered {
        Some(e) => format!("{reason}; a command may have been lost: {e}"),
        None => reason,
    }
}

/// Records the messages that arrived while a request waited for its reply.
fn drain_pending(session: &mut Session, run: &mut Run<'_>) -> Result<(), RecorderError> {
    while let Some(m) = session.take_pending() {
        run.on_message(m, session)?;
    }
    Ok(())
}

/// The SpinUp command an experiment sends.
pub fn spin_up_command(spec: &ExperimentSpec) -> SpinUp {
    SpinUp {
        target_rad_s: spec.omega_rad_s as f32,
        ramp_rad_s2: spec.ramp_rad_s2 as f32,
        settle_tolerance_rad_s: spec.settle_tolerance_rad_s as f32,
        hold_ms: (spec.hold_s * 1000.0).round() as u32,
    }
}

/// The Brake command an experiment sends.
pub fn brake_command(spec: &ExperimentSpec) -> Brake {
    match spec.brake {
        BrakeMode::Ramp { time_s } => Brake::Ramp {
            duration_us: (time_s * 1e6).round() as u32,
        },
        BrakeMode::MaxEffort => Brake::MaxEffort,
    }
}

/// An experiment the device would refuse, found before anything is sent.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LimitError {
    /// A number of the spec cannot be flown at all.
    #[error(transparent)]
    Spec(#[from] SpecError),
    /// The device would refuse the SpinUp.
    #[error(
        "the device would refuse spin_up ({reason}): omega {omega_rad_s} rad/s must be \
         positive, at most its maximum speed {max_rad_s} rad/s and below \
         {TARGET_TRIP_MARGIN} x that"
    )]
    SpinUp {
        /// The Nack reason the device would give.
        reason: &'static str,
        /// The target asked for, rad/s.
        omega_rad_s: f64,
        /// The device's maximum speed (its overspeed trip), rad/s.
        max_rad_s: f32,
    },
    /// The device would refuse the Brake.
    #[error("the device would refuse brake ({reason}): a ramp must last at least 1 µs")]
    Brake {
        /// The Nack reason the device would give.
        reason: &'static str,
    },
}

/// Checks an experiment against the device's `limits` with the rules the firmware
/// applies to the commands it would receive (the spec's own checks first), so that
/// an experiment the device would refuse is refused before anything moves. The
/// trip speed is the device's maximum, as [`hopbench_model::experiment::device_config`]
/// configures it.
pub fn check_device_limits(
    spec: &ExperimentSpec,
    limits: &hopbench_protocol::Limits,
) -> Result<(), LimitError> {
    spec.validate()?;
    let max = limits.max_speed_rad_s;
    validate_spin_up(&spin_up_command(spec), max, max).map_err(|r| LimitError::SpinUp {
        reason: r.name(),
        omega_rad_s: spec.omega_rad_s,
        max_rad_s: max,
    })?;
    validate_brake(&brake_command(spec)).map_err(|r| LimitError::Brake { reason: r.name() })
}

/// Runs one experiment on a configured session, recording into `recorder`, and
/// returns its outcome. `shutdown` asks for a controlled stop: the motor is
/// stopped, the experiment ends as aborted and the file stays complete.
pub async fn run_experiment(
    session: &mut Session,
    spec: &ExperimentSpec,
    recorder: &mut Recorder,
    shutdown: &CancellationToken,
) -> Result<ExperimentOutcome, ExperimentError> {
    spec.validate()?;
    let base = *session.config().ok_or(ExperimentError::NotConfigured)?;
    recorder.set_epoch(session.epoch_ns());
    let sample_time_us = base.sample_time_us.max(1) as u64;
    let start_us = session.device_time_us();
    let start = ExperimentStart {
        id: spec.id.clone(),
        epoch_ns: session.epoch_ns(),
        omega_target_rad_s: spec.omega_rad_s,
        brake_time_s: spec.brake_time_s(),
        planned_brake_time_s: spec.planned_brake_time_s,
        ramp_rad_s2: spec.ramp_rad_s2,
        settle_tolerance_rad_s: spec.settle_tolerance_rad_s,
        hold_s: spec.hold_s,
        decimation: spec.decimation as u32,
        sample_time_s: sample_time_us as f64 * 1e-6,
        slope_deg: spec.slope_deg,
        target_m: spec.target_m,
    };
    recorder.experiment(&ExperimentRecord::Start(start.clone()), start_us)?;
    let mut run = Run {
        spec,
        recorder,
        gaps: SampleGaps::new(spec.decimation as u32),
        peak_current: 0.0,
        measure: ExperimentAccumulator::new(start),
        brake_start_us: None,
        phase: Phase::Idle,
        left_idle: false,
        settled: false,
        settle_timeout: false,
        last_speed: 0.0,
        fault: None,
        watchdog: false,
        start_us,
        last_us: start_us,
        last_link_us: start_us,
        unanswered: None,
    };
    let result = drive(session, &mut run, base, shutdown).await?;
    finish(session, run, result).await
}

async fn drive(
    session: &mut Session,
    run: &mut Run<'_>,
    base: hopbench_protocol::Config,
    shutdown: &CancellationToken,
) -> Result<Result<(), Abort>, RecorderError> {
    let spec = run.spec;
    // Start from Idle, with this experiment's decimation.
    match session.ensure_idle(Duration::from_secs(10)).await {
        Ok(_) => {}
        Err(SessionError::Nack { reason, request }) => {
            return Ok(Err(Abort::Reason(format!(
                "device refused {request}: {}",
                reason.name()
            ))))
        }
        Err(e) => return Ok(Err(Abort::Link(e))),
    }
    session.discard_pending();
    if base.telemetry_decimation != spec.decimation {
        let cfg = hopbench_protocol::Config {
            telemetry_decimation: spec.decimation,
            ..base
        };
        match session.configure(cfg).await {
            Ok(()) => {}
            Err(SessionError::Nack { reason, .. }) => {
                run.nack(&HostMessage::Configure(cfg), reason)?;
                return Ok(Err(Abort::Reason(format!(
                    "device refused configure: {}",
                    reason.name()
                ))));
            }
            Err(e) => return Ok(Err(Abort::Link(e))),
        }
        session.discard_pending();
    }
    let spin = HostMessage::SpinUp(spin_up_command(spec));
    let t_spin = session.device_time_us();
    if let Err(a) = command(session, run, spin).await? {
        return Ok(Err(a));
    }
    let us = |s: f64| (s * 1e6).round() as u64;
    let settle_deadline =
        t_spin + us(spec.omega_rad_s / spec.ramp_rad_s2 + spec.hold_s + spec.settle_timeout_s);
    let mut stage = Stage::SpinningUp;
    let mut stop_deadline = u64::MAX;
    let mut stop_sent = false;
    loop {
        if shutdown.is_cancelled() && !stop_sent {
            stop_sent = true;
            stage = Stage::Stopping;
            stop_deadline = run.last_us + us(10.0);
            let _ = command(session, run, HostMessage::Stop).await?;
        }
        if let Some(f) = &run.fault {
            return Ok(Err(Abort::Reason(f.clone())));
        }
        if run.watchdog {
            return Ok(Err(Abort::Reason(
                "device watchdog expired: the host link was silent".into(),
            )));
        }
        match stage {
            Stage::SpinningUp => {
                let in_hold = run.phase == Phase::Hold;
                // Deadlines are taken where the device waits for us, so a mock run
                // flat out brakes on the same tick every time.
                let timed_out = session.device_waiting() && run.last_us >= settle_deadline;
                if run.settled || (in_hold && timed_out) {
                    if !run.settled {
                        // Braking on the timeout: an event of the recording, so replay
                        // counts it without guessing.
                        run.settle_timeout = true;
                        let event = EventRecord {
                            index: 0,
                            time_us: run.last_us,
                            kind: EventKindRecord::SettleTimeout {
                                speed_rad_s: run.last_speed,
                                waited_s: run.last_us.saturating_sub(t_spin) as f64 * 1e-6,
                            },
                        };
                        run.recorder.event(&event)?;
                        run.measure.event(&event.kind);
                    }
                    let brake = brake_command(spec);
                    if let Err(a) = send_brake(session, run, brake).await? {
                        return Ok(Err(a));
                    }
                    stage = Stage::Braking;
                    stop_deadline =
                        run.last_us + us(spec.brake_time_s().unwrap_or(0.0) + spec.stop_timeout_s);
                } else if timed_out && run.last_us >= settle_deadline + us(spec.stop_timeout_s) {
                    let reason = format!(
                        "spin-up did not reach Hold within {:.3} s of device time (phase {})",
                        (run.last_us - t_spin) as f64 * 1e-6,
                        run.phase.name()
                    );
                    return Ok(Err(Abort::Reason(with_unanswered(reason, run))));
                } else if run.left_idle && run.phase == Phase::Idle {
                    return Ok(Err(Abort::Reason(
                        "the device returned to idle during spin-up".into(),
                    )));
                }
            }
            Stage::Braking | Stage::Stopping => {
                if run.phase == Phase::Idle && (stop_sent || run.brake_start_us.is_some()) {
                    return Ok(if stop_sent {
                        Err(Abort::Reason(
                            "interrupted: controlled stop on request".into(),
                        ))
                    } else {
                        Ok(())
                    });
                }
                if run.last_us > stop_deadline && session.device_waiting() {
                    let reason = format!(
                        "the flywheel did not stop in time (phase {} at {:.3} s of device time)",
                        run.phase.name(),
                        (run.last_us - run.start_us) as f64 * 1e-6
                    );
                    return Ok(Err(Abort::Reason(with_unanswered(reason, run))));
                }
            }
        }
        let msg = tokio::select! {
            biased;
            _ = shutdown.cancelled(), if !stop_sent => continue,
            m = session.next_message() => m,
        };
        match msg {
            Ok(m) => run.on_message(m, session)?,
            Err(e) => return Ok(Err(Abort::Link(e))),
        }
    }
}

async fn finish(
    session: &mut Session,
    run: Run<'_>,
    result: Result<(), Abort>,
) -> Result<ExperimentOutcome, ExperimentError> {
    let (outcome, reason) = match result {
        Ok(()) => (Outcome::Completed, None),
        Err(Abort::Reason(r)) => (Outcome::Aborted, Some(r)),
        Err(Abort::Link(e @ SessionError::DeviceReset { .. })) => (
            Outcome::Aborted,
            Some(format!("{e}: the experiment is lost")),
        ),
        Err(Abort::Link(e)) => (Outcome::Aborted, Some(format!("link lost: {e}"))),
    };
    let mut run = run;
    // Leave the motor stopped whatever happened, if the link still works.
    let moving = !matches!(run.phase, Phase::Idle | Phase::Fault | Phase::Stopping);
    if outcome == Outcome::Aborted && session.closed().is_none() && moving {
        let _ = session.command_attempts(HostMessage::Stop, 1).await;
    }
    let device_link = if session.closed().is_none() {
        match session.status().await {
            Ok(st) => Some(LinkRecord::from_counters(st.time_us, &st.link)),
            Err(_) => None,
        }
    } else {
        None
    };
    drain_pending(session, &mut run)?;
    session.discard_pending();
    let host_link = session.link_record(run.last_us);
    run.recorder.link(&host_link)?;
    let end = ExperimentEnd {
        id: run.spec.id.clone(),
        outcome,
        reason: reason.clone(),
        samples: run.gaps.received,
        samples_lost: run.gaps.lost,
        host_link,
        device_link,
    };
    run.recorder
        .experiment(&ExperimentRecord::End(end.clone()), run.last_us)?;
    run.recorder.flush()?;
    let measured = run.measure.finish(Some(end)).measurement;
    Ok(ExperimentOutcome {
        id: run.spec.id.clone(),
        outcome,
        reason,
        settled: run.settled,
        settle_timeout: run.settle_timeout,
        omega_f_rad_s: measured.as_ref().ok().map(|m| m.omega_f_rad_s),
        braking_time_s: measured.as_ref().ok().map(|m| m.brake_time_s),
        tracking: measured.as_ref().ok().and_then(|m| m.tracking),
        planned_brake_time_s: measured.as_ref().ok().and_then(|m| m.planned_brake_time_s),
        brake_time_vs_plan: measured.as_ref().ok().and_then(|m| m.brake_time_vs_plan),
        not_measured: measured.err(),
        peak_current_a: run.peak_current,
        samples: run.gaps.received,
        samples_lost: run.gaps.lost,
        duration_s: (run.last_us - run.start_us) as f64 * 1e-6,
        host_link,
        device_link,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::session::SessionOptions;
    use hopbench_model::params::Params;
    use hopbench_recording::writer::RecordingInfo;
    use hopbench_recording::{TelemetryRecord, TOPIC_EXPERIMENT, TOPIC_TELEMETRY};
    use hopbench_sim::{spawn_in_process, Advertise, FaultConfig, MockOptions, MockSummary};
    use tokio::task::JoinHandle;

    #[test]
    fn experiments_the_device_would_refuse_are_found_before_sending() {
        let limits = hopbench_firmware::DeviceParams::mkr1000_default().limits;
        let ok = ExperimentSpec::new("a", 300.0, BrakeMode::for_time(0.2));
        check_device_limits(&ok, &limits).unwrap();
        let fast = ExperimentSpec::new("a", 1e9, BrakeMode::for_time(0.2));
        let e = check_device_limits(&fast, &limits).unwrap_err();
        assert!(
            matches!(
                e,
                LimitError::SpinUp {
                    reason: "out_of_limits",
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("1000000000 rad/s"), "{e}");
        // Just below the margin flies, at it the device refuses.
        let edge = TARGET_TRIP_MARGIN * limits.max_speed_rad_s;
        let below = ExperimentSpec::new("a", f64::from(edge) * 0.999, BrakeMode::MaxEffort);
        check_device_limits(&below, &limits).unwrap();
        let at = ExperimentSpec::new("a", f64::from(edge), BrakeMode::MaxEffort);
        assert!(check_device_limits(&at, &limits).is_err());
        // A brake time the wire cannot carry is the spec's own refusal.
        let long = ExperimentSpec::new("a", 300.0, BrakeMode::for_time(1e9));
        let e = check_device_limits(&long, &limits).unwrap_err();
        assert!(matches!(e, LimitError::Spec(_)), "{e}");
        assert!(e.to_string().contains("brake time"), "{e}");
        // A ramp that rounds to 0 µs is a Nack on the device.
        let short = ExperimentSpec::new("a", 300.0, BrakeMode::for_time(1e-7));
        let e = check_device_limits(&short, &limits).unwrap_err();
        assert!(
            matches!(
                e,
                LimitError::Brake {
                    reason: "bad_parameter"
                }
            ),
            "{e}"
        );
    }

    async fn connect(
        options: MockOptions,
    ) -> (Session, JoinHandle<MockSummary>, CancellationToken) {
        let params = Params::default_paper();
        let stop = CancellationToken::new();
        let (stream, task) = spawn_in_process(&params, options, stop.clone()).unwrap();
        let mut s = Session::connect(stream, SessionOptions::default())
            .await
            .unwrap();
        let cfg = hopbench_model::experiment::device_config(
            &params,
            &hopbench_model::experiment::ControllerSpec::DEFAULT,
            &s.info().facts(),
            1,
        )
        .unwrap();
        s.configure(cfg).await.unwrap();
        (s, task, stop)
    }

    fn recorder(dir: &tempfile::TempDir, s: &Session) -> Recorder {
        Recorder::create(
            &dir.path().join("e.mcap"),
            &RecordingInfo {
                run: s.run_metadata(),
                robot_toml: Params::default_paper().to_toml_string(),
            },
        )
        .unwrap()
    }

    fn telemetry(path: &std::path::Path) -> (Vec<TelemetryRecord>, Vec<serde_json::Value>) {
        let bytes = std::fs::read(path).unwrap();
        let mut t = Vec::new();
        let mut e = Vec::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            if m.channel.topic == TOPIC_TELEMETRY {
                t.push(serde_json::from_slice(&m.data).unwrap());
            } else if m.channel.topic == TOPIC_EXPERIMENT {
                e.push(serde_json::from_slice(&m.data).unwrap());
            }
        }
        (t, e)
    }

    /// A ramp brake from `omega`, settled within 3 %: the state feedback without
    /// integral action holds a few rad/s short of its reference on the mock's
    /// friction, more than the default 2 rad/s tolerance at these speeds.
    fn spec(omega: f64, dt: f64) -> ExperimentSpec {
        let mut spec = ExperimentSpec::new("t", omega, BrakeMode::Ramp { time_s: dt });
        spec.settle_tolerance_rad_s = 0.03 * omega;
        spec
    }

    #[tokio::test(start_paused = true)]
    async fn a_brake_completes_and_every_sample_is_recorded() {
        let (mut s, _task, _stop) = connect(MockOptions::default()).await;
        let dir = tempfile::tempdir().unwrap();
        let mut rec = recorder(&dir, &s);
        let out = run_experiment(
            &mut s,
            &spec(300.0, 0.3),
            &mut rec,
            &CancellationToken::new(),
        )
        .await
        .unwrap();
        let path = rec.finish().unwrap();
        assert_eq!(out.outcome, Outcome::Completed, "{:?}", out.reason);
        assert!(out.settled);
        assert!(!out.settle_timeout);
        assert_eq!(out.planned_brake_time_s, Some(0.3));
        let t = out.tracking.unwrap();
        assert!(
            t.rms_error_rad_s > 0.0 && t.peak_error_rad_s >= t.rms_error_rad_s,
            "{t:?}"
        );
        let w = out.omega_f_rad_s.unwrap();
        assert!((w - 300.0).abs() < 0.03 * 300.0, "omega_f {w}");
        let dt = out.braking_time_s.unwrap();
        assert!((0.25..0.45).contains(&dt), "braking time {dt}");
        assert!(
            out.peak_current_a > 0.5 && out.peak_current_a < 2.2,
            "{}",
            out.peak_current_a
        );
        assert_eq!(out.samples_lost, 0);
        let (t, e) = telemetry(&path);
        assert_eq!(t.len() as u64, out.samples);
        assert!(
            t.windows(2).all(|p| p[1].index == p[0].index + 1),
            "contiguous"
        );
        let span_us = t.last().unwrap().time_us - t[0].time_us;
        assert_eq!(span_us / 500 + 1, out.samples, "one sample per tick");
        assert_eq!(e.len(), 2);
        assert_eq!(e[1]["outcome"], "completed");
    }

    async fn fly(options: MockOptions) -> (ExperimentOutcome, Session, MockSummary) {
        let (mut s, task, stop) = connect(options).await;
        let dir = tempfile::tempdir().unwrap();
        let mut rec = recorder(&dir, &s);
        let out = run_experiment(
            &mut s,
            &spec(300.0, 0.3),
            &mut rec,
            &CancellationToken::new(),
        )
        .await
        .unwrap();
        rec.finish().unwrap();
        stop.cancel();
        let summary = task.await.unwrap();
        (out, s, summary)
    }

    fn faults(faults: FaultConfig) -> MockOptions {
        MockOptions {
            faults,
            ..MockOptions::default()
        }
    }

    /// Every frame of the Brake lost on its way to the device: the brake is sent
    /// again while the device still holds, and the experiment ends naming the
    /// request, each of its sequence numbers and the Ack that never came (not "the
    /// flywheel did not stop in time").
    #[tokio::test(start_paused = true)]
    async fn a_lost_brake_command_is_retried_and_then_named() {
        let (out, s, summary) = fly(faults(FaultConfig {
            drop_request: Some("brake"),
            ..FaultConfig::default()
        }))
        .await;
        let attempts = s.options().attempts;
        assert_eq!(out.outcome, Outcome::Aborted);
        let why = out.reason.unwrap();
        assert!(
            why.starts_with(&format!(
                "the brake command was lost: no reply to brake: sent {attempts} time(s) \
                 (sequence numbers "
            )),
            "{why}"
        );
        assert!(
            why.ends_with(&format!(
                "waiting {:?} each, and its ack never came; the device's status still \
                 showed hold",
                s.options().reply_timeout
            )),
            "{why}"
        );
        assert_eq!(summary.faults.requests_dropped, attempts as u64);
        assert!(!why.contains("did not stop in time"), "{why}");
    }

    /// Frames sent twice: the host drops each copy by its sequence number and counts
    /// it, so the experiment records exactly what a clean link gives.
    #[tokio::test(start_paused = true)]
    async fn duplicated_frames_are_dropped_and_counted() {
        let (clean, _, _) = fly(MockOptions::default()).await;
        let (dup, s, summary) = fly(faults(FaultConfig {
            seed: 5,
            duplicate_rate: 0.05,
            ..FaultConfig::default()
        }))
        .await;
        assert_eq!(dup.outcome, Outcome::Completed, "{:?}", dup.reason);
        assert!(dup.host_link.duplicates > 0, "{:?}", dup.host_link);
        assert_eq!(dup.host_link.duplicates, s.duplicates());
        assert!(dup.host_link.duplicates as u64 <= summary.faults.frames_duplicated);
        assert_eq!(dup.host_link.sequence_gaps, 0);
        assert_eq!(
            (dup.samples, dup.omega_f_rad_s, dup.braking_time_s),
            (clean.samples, clean.omega_f_rad_s, clean.braking_time_s)
        );
        assert_eq!(clean.host_link.duplicates, 0);
    }

    /// The board reboots during the spin-up: the experiment ends aborted, and says the
    /// device reset (its recording's end record carries the reason, replay calls it
    /// invalid).
    #[tokio::test(start_paused = true)]
    async fn a_reset_mid_experiment_aborts_it_and_says_so() {
        let (out, mut s, summary) = fly(faults(FaultConfig {
            reset_at_ms: Some(300),
            ..FaultConfig::default()
        }))
        .await;
        assert_eq!(summary.faults.resets, 1);
        assert_eq!(out.outcome, Outcome::Aborted);
        let why = out.reason.unwrap();
        assert!(
            why.starts_with("device reset: its frame sequence numbers restarted"),
            "{why}"
        );
        assert!(why.ends_with("the experiment is lost"), "{why}");
        assert!(out.not_measured.is_some());
        // The mock was stopped after the flight: nothing more to ask.
        assert!(s.status().await.is_err());
    }

    /// The board reboots while the host idles between two experiments: the next one
    /// runs the handshake and the configuration again and completes.
    #[tokio::test(start_paused = true)]
    async fn a_reset_between_experiments_is_recovered_before_the_next() {
        let between_ms = {
            let (mut s, _task, _stop) = connect(MockOptions::default()).await;
            let dir = tempfile::tempdir().unwrap();
            let mut rec = recorder(&dir, &s);
            let sp = spec(300.0, 0.3);
            run_experiment(&mut s, &sp, &mut rec, &CancellationToken::new())
                .await
                .unwrap();
            s.device_time_us() / 1000 + 30
        };
        let (mut s, task, stop) = connect(faults(FaultConfig {
            reset_at_ms: Some(between_ms),
            ..FaultConfig::default()
        }))
        .await;
        let config = *s.config().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let mut rec = recorder(&dir, &s);
        let sp = spec(300.0, 0.3);
        let first = run_experiment(&mut s, &sp, &mut rec, &CancellationToken::new())
            .await
            .unwrap();
        assert_eq!(first.outcome, Outcome::Completed, "{:?}", first.reason);
        // Idle between experiments: telemetry until the reset shows.
        let mut seen = 0;
        let reset = loop {
            match s.next_message().await {
                Ok(_) => seen += 1,
                Err(e) => break e,
            }
            assert!(seen < 10_000, "no reset seen");
        };
        assert!(
            matches!(reset, SessionError::DeviceReset { .. }),
            "{reset:?}"
        );
        let second = run_experiment(&mut s, &sp, &mut rec, &CancellationToken::new())
            .await
            .unwrap();
        assert_eq!(second.outcome, Outcome::Completed, "{:?}", second.reason);
        let status = s.status().await.unwrap();
        assert!(status.configured, "configured again");
        assert_eq!(s.config(), Some(&config));
        stop.cancel();
        assert_eq!(task.await.unwrap().faults.resets, 1);
    }

    #[tokio::test(start_paused = true)]
    async fn low_speeds_under_track_and_still_brake() {
        let (mut s, _task, _stop) = connect(MockOptions::default()).await;
        let dir = tempfile::tempdir().unwrap();
        let mut rec = recorder(&dir, &s);
        let mut sp = spec(60.0, 0.2);
        sp.settle_tolerance_rad_s = 1.0;
        sp.settle_timeout_s = 0.3;
        let out = run_experiment(&mut s, &sp, &mut rec, &CancellationToken::new())
            .await
            .unwrap();
        let path = rec.finish().unwrap();
        assert_eq!(out.outcome, Outcome::Completed, "{:?}", out.reason);
        let w = out.omega_f_rad_s.unwrap();
        assert!(w < 0.95 * 60.0, "Coulomb friction leaves a deficit: {w}");
        assert!(!out.settled);
        assert!(out.settle_timeout);
        // The timeout is an event of the recording, and replay reads it, with the
        // tracking figures the live measurement printed.
        let mut timeouts = Vec::new();
        hopbench_recording::reader::read_recording(&path, |item| {
            if let hopbench_recording::reader::RecordItem::Event(e) = item {
                if let EventKindRecord::SettleTimeout {
                    speed_rad_s,
                    waited_s,
                } = e.kind
                {
                    timeouts.push((speed_rad_s, waited_s));
                }
            }
        })
        .unwrap();
        assert_eq!(timeouts.len(), 1, "{timeouts:?}");
        let (speed, waited) = timeouts[0];
        assert!(
            speed < 59.0 && waited > 0.3,
            "{speed} rad/s after {waited} s"
        );
        let scored = crate::replay::score_file(&path, &Default::default()).unwrap();
        let r = &scored.experiments[0];
        assert_eq!(r.settle, crate::replay::Settle::Timeout);
        assert_eq!(r.settle_timeout(), Some(true));
        assert_eq!(r.measurement.unwrap().tracking, out.tracking);
    }

    #[tokio::test(start_paused = true)]
    async fn decimation_thins_the_telemetry_without_counting_loss() {
        let (mut s, _task, _stop) = connect(MockOptions::default()).await;
        let dir = tempfile::tempdir().unwrap();
        let mut rec = recorder(&dir, &s);
        let mut sp = spec(200.0, 0.2);
        sp.decimation = 10;
        let out = run_experiment(&mut s, &sp, &mut rec, &CancellationToken::new())
            .await
            .unwrap();
        let path = rec.finish().unwrap();
        assert_eq!(out.outcome, Outcome::Completed, "{:?}", out.reason);
        let (t, _) = telemetry(&path);
        assert!(t.len() > 50, "{} samples", t.len());
        assert!(t.windows(2).all(|p| p[1].index == p[0].index + 10));
        assert_eq!(out.samples_lost, 0);
        assert_eq!(t.len() as u64, out.samples);
    }

    #[tokio::test(start_paused = true)]
    async fn corruption_is_counted_and_survived() {
        let (mut s, _task, _stop) = connect(MockOptions {
            faults: FaultConfig {
                seed: 3,
                corrupt_rate: 2e-4,
                ..FaultConfig::default()
            },
            ..MockOptions::default()
        })
        .await;
        let dir = tempfile::tempdir().unwrap();
        let mut rec = recorder(&dir, &s);
        let out = run_experiment(
            &mut s,
            &spec(300.0, 0.3),
            &mut rec,
            &CancellationToken::new(),
        )
        .await
        .unwrap();
        rec.finish().unwrap();
        assert_eq!(out.outcome, Outcome::Completed, "{:?}", out.reason);
        let rejected = out.host_link.bad_crc + out.host_link.bad_cobs;
        assert!(rejected > 0, "{:?}", out.host_link);
        assert!(
            out.samples_lost > 0,
            "lost samples are counted, never silent"
        );
        assert!(out.samples > 1000);
    }

    #[tokio::test(start_paused = true)]
    async fn heavy_corruption_drops_and_stalls_never_hang_the_host() {
        let (mut s, _task, _stop) = connect(MockOptions {
            faults: FaultConfig {
                seed: 9,
                corrupt_rate: 1e-3,
                drop_rate: 5e-4,
                stall_after_frames: Some(100),
                stall_ms: 2000,
                ..FaultConfig::default()
            },
            ..MockOptions::default()
        })
        .await;
        let dir = tempfile::tempdir().unwrap();
        let mut rec = recorder(&dir, &s);
        let out = run_experiment(
            &mut s,
            &spec(300.0, 0.3),
            &mut rec,
            &CancellationToken::new(),
        )
        .await
        .unwrap();
        let path = rec.finish().unwrap();
        assert_eq!(out.outcome, Outcome::Completed, "{:?}", out.reason);
        assert!(
            (out.host_link.bad_crc + out.host_link.bad_cobs + out.host_link.undecodable) > 10,
            "{:?}",
            out.host_link
        );
        assert!(out.samples_lost > 0);
        assert_eq!(telemetry(&path).0.len() as u64, out.samples);
    }

    #[tokio::test(start_paused = true)]
    async fn a_disconnect_mid_experiment_aborts_and_keeps_what_arrived() {
        let (mut s, task, _stop) = connect(MockOptions {
            faults: FaultConfig {
                disconnect_after_frames: Some(150),
                ..FaultConfig::default()
            },
            ..MockOptions::default()
        })
        .await;
        let dir = tempfile::tempdir().unwrap();
        let mut rec = recorder(&dir, &s);
        let out = run_experiment(
            &mut s,
            &spec(300.0, 0.3),
            &mut rec,
            &CancellationToken::new(),
        )
        .await
        .unwrap();
        let path = rec.finish().unwrap();
        assert_eq!(out.outcome, Outcome::Aborted);
        let reason = out.reason.unwrap();
        assert!(reason.contains("link lost"), "{reason}");
        let (t, e) = telemetry(&path);
        assert_eq!(t.len() as u64, out.samples);
        assert!(out.samples > 100);
        assert_eq!(e[1]["outcome"], "aborted");
        assert_eq!(
            task.await.unwrap().exit,
            hopbench_sim::MockExit::Disconnected
        );
    }

    #[tokio::test(start_paused = true)]
    async fn shutdown_stops_the_motor_and_aborts() {
        let (mut s, _task, _stop) = connect(MockOptions::default()).await;
        let dir = tempfile::tempdir().unwrap();
        let mut rec = recorder(&dir, &s);
        let shutdown = CancellationToken::new();
        shutdown.cancel();
        let out = run_experiment(&mut s, &spec(300.0, 0.3), &mut rec, &shutdown)
            .await
            .unwrap();
        rec.finish().unwrap();
        assert_eq!(out.outcome, Outcome::Aborted);
        assert!(out.reason.unwrap().contains("interrupted"));
        let st = s.status().await.unwrap();
        assert_eq!(st.phase, Phase::Idle);
    }

    #[tokio::test(start_paused = true)]
    async fn a_refused_spin_up_is_recorded_as_a_nack() {
        let (mut s, _task, _stop) = connect(MockOptions::default()).await;
        let dir = tempfile::tempdir().unwrap();
        let mut rec = recorder(&dir, &s);
        let out = run_experiment(
            &mut s,
            &spec(5000.0, 0.3),
            &mut rec,
            &CancellationToken::new(),
        )
        .await
        .unwrap();
        rec.finish().unwrap();
        assert_eq!(out.outcome, Outcome::Aborted);
        let reason = out.reason.unwrap();
        assert!(
            reason.contains("spin_up") && reason.contains("out_of_limits"),
            "{reason}"
        );
    }

    #[tokio::test(start_paused = true)]
    async fn a_version_mismatch_is_refused_naming_both_versions() {
        let params = Params::default_paper();
        let (stream, _task) = spawn_in_process(
            &params,
            MockOptions {
                advertise: Advertise {
                    protocol_version: Some(9),
                    schema_fingerprint: Some(0xdead_beef),
                },
                ..MockOptions::default()
            },
            CancellationToken::new(),
        )
        .unwrap();
        let err = Session::connect(stream, SessionOptions::default())
            .await
            .err()
            .unwrap();
        let msg = err.to_string();
        assert!(
            msg.contains("version 9") && msg.contains("0xdeadbeef"),
            "{msg}"
        );
        assert!(
            msg.contains(&format!("version {}", hopbench_protocol::PROTOCOL_VERSION)),
            "{msg}"
        );
    }

    #[tokio::test(start_paused = true)]
    async fn the_same_seed_gives_the_same_recording() {
        let run = || async {
            let (mut s, _task, _stop) = connect(MockOptions::default()).await;
            let dir = tempfile::tempdir().unwrap();
            let mut rec = recorder(&dir, &s);
            run_experiment(
                &mut s,
                &spec(250.0, 0.2),
                &mut rec,
                &CancellationToken::new(),
            )
            .await
            .unwrap();
            let (t, _) = telemetry(&rec.finish().unwrap());
            t
        };
        let a = run().await;
        let b = run().await;
        assert_eq!(a, b);
    }

    #[test]
    fn the_same_seed_gives_the_same_recording_with_real_threads_and_clock() {
        // Host and mock on two worker threads, racing for real: the sync points
        // make the commands land on the same ticks anyway, whether the brake
        // follows the Settled event or the settle deadline (an under-tracking
        // low speed never settles).
        let run = |sp: ExperimentSpec| {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()
                .unwrap();
            rt.block_on(async {
                let (mut s, _task, _stop) = connect(MockOptions::default()).await;
                let dir = tempfile::tempdir().unwrap();
                let mut rec = recorder(&dir, &s);
                let out = run_experiment(&mut s, &sp, &mut rec, &CancellationToken::new())
                    .await
                    .unwrap();
                assert_eq!(out.outcome, Outcome::Completed, "{:?}", out.reason);
                (out.settled, telemetry(&rec.finish().unwrap()).0)
            })
        };
        let mut slow = spec(60.0, 0.2);
        slow.settle_tolerance_rad_s = 1.0;
        slow.settle_timeout_s = 0.5;
        for (sp, settles) in [(spec(320.0, 0.25), true), (slow, false)] {
            let (settled, a) = run(sp.clone());
            let (_, b) = run(sp);
            assert_eq!(settled, settles);
            assert!(a.len() > 1000);
            assert!(a == b, "runs differ ({} and {} samples)", a.len(), b.len());
        }
    }

    #[test]
    fn specs_are_checked_before_anything_moves() {
        let mut sp = spec(300.0, 0.3);
        sp.omega_rad_s = f64::NAN;
        assert!(sp.validate().unwrap_err().to_string().contains("omega"));
        let sp = spec(300.0, -1.0);
        assert!(sp
            .validate()
            .unwrap_err()
            .to_string()
            .contains("brake time"));
    }
}
