//! `hopbench brake`: one braking experiment on a device, recorded to MCAP.
//!
//! Spin up to omega, hold, brake in the given time (or at maximum effort), stop;
//! print the reached omega_f, the measured braking time, the peak current, link
//! statistics and the verdict: the finished recording is scored by the replay's own
//! scoring (`replay::score_file`), so the verdict, its reason and, with a slope and a
//! distance, the landing are exactly what `hopbench replay` says of the same file.
//! SIGINT/SIGTERM stop the motor (controlled stop), finish the file and exit with
//! status 130 ([`crate::shutdown`]); a second SIGINT exits at once.
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context};
use tokio_util::sync::CancellationToken;

use super::mock::MockArgs;
use super::Global;
use hopbench_bench::experiment::{run_experiment, BrakeMode, ExperimentOutcome, ExperimentSpec};
use hopbench_bench::link::session::{Session, SessionOptions};
use hopbench_bench::link::transport::DeviceSpec;
use hopbench_bench::replay::{score_file, ExperimentResult, ModelChoice, ReplayOptions};
use hopbench_model::experiment::{device_config, spec_for_plan, ControllerSpec, SpinUpProfile};
use hopbench_model::params::Params;
use hopbench_model::planner::{plan, PlanMode};
use hopbench_recording::writer::{Recorder, RecordingInfo};
use hopbench_recording::{LinkRecord, Outcome};

/// Exit status of an aborted experiment.
pub const EXIT_ABORTED: u8 = 1;

/// Which planner `--plan` uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PlanModeArg {
    /// The paper's ideal brake.
    Paper,
    /// The supply-limited brake.
    Compensated,
}

/// Arguments of `hopbench brake`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Flywheel speed to reach before braking, rad/s.
    #[arg(
        long,
        value_name = "W",
        required_unless_present = "plan",
        allow_negative_numbers = true
    )]
    pub omega: Option<f64>,
    /// Braking time dt, s (a linear ramp to zero).
    #[arg(
        long,
        value_name = "S",
        conflicts_with = "max_effort",
        allow_negative_numbers = true
    )]
    pub brake_time: Option<f64>,
    /// Brake at maximum effort (full voltage inversion) instead of a timed ramp.
    #[arg(long)]
    pub max_effort: bool,
    /// Take omega and the braking time from the planner for --distance on --slope.
    #[arg(long, requires_all = ["distance", "slope"], conflicts_with_all = ["omega", "brake_time", "max_effort"])]
    pub plan: bool,
    /// Planner for --plan (the paper's by default, as campaigns and daemon jobs).
    #[arg(long, value_enum, default_value_t = PlanModeArg::Paper)]
    pub plan_mode: PlanModeArg,
    /// Surface slope of the hop, degrees (with --distance: predict the landing).
    #[arg(long, value_name = "DEG", allow_hyphen_values = true)]
    pub slope: Option<f64>,
    /// Target hop distance, m.
    #[arg(long, value_name = "M")]
    pub distance: Option<f64>,
    /// Controller configured on the device: paper, state-feedback or integral (the
    /// designed kinds for the paper's targets, 0.1 s and 0 %; as a campaign file's
    /// `[controller] kind`).
    #[arg(long, value_name = "KIND", default_value = "state-feedback", value_parser = super::plan::parse_kind)]
    pub controller: ControllerSpec,
    /// The device: auto (the single attached MKR1000), mock (in process) or a path.
    #[arg(long, value_name = "DEV", default_value = "auto")]
    pub device: DeviceSpec,
    /// Recording to write (default brake-<unix time>.mcap).
    #[arg(long, value_name = "FILE.mcap")]
    pub out: Option<PathBuf>,
    /// Telemetry decimation: record one sample every N ticks.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub decimation: u16,
    /// Spin-up ramp, rad/s^2.
    #[arg(long, value_name = "RATE", default_value_t = SpinUpProfile::DEFAULT.ramp_rad_s2)]
    pub ramp: f64,
    /// Hold time before braking, s.
    #[arg(long, value_name = "S", default_value_t = SpinUpProfile::DEFAULT.hold_s)]
    pub hold: f64,
    /// Speed error under which the flywheel counts as settled, rad/s.
    #[arg(long, value_name = "W", default_value_t = SpinUpProfile::DEFAULT.settle_tolerance_rad_s)]
    pub settle_tolerance: f64,
    /// Experiment id in the recording.
    #[arg(long, default_value = "brake")]
    pub id: String,
    /// Wall-clock time without data after which the link counts as lost, s.
    #[arg(long, value_name = "S", default_value_t = 5.0)]
    pub link_timeout: f64,
    /// Print the result as JSON.
    #[arg(long)]
    pub json: bool,
    /// Options of `--device mock`.
    #[command(flatten)]
    pub mock: MockArgs,
}

fn default_out() -> PathBuf {
    super::stamped_path("brake-", ".mcap")
}

/// The experiment the arguments ask for: with `--plan`, the one
/// [`spec_for_plan`] that campaigns and the daemon fly too.
fn spec_of(args: &Args, params: &Params) -> anyhow::Result<ExperimentSpec> {
    let profile = SpinUpProfile {
        ramp_rad_s2: args.ramp,
        hold_s: args.hold,
        settle_tolerance_rad_s: args.settle_tolerance,
    };
    let spec = if args.plan {
        let (d, s) = (args.distance.unwrap_or(0.0), args.slope.unwrap_or(0.0));
        let mode = match args.plan_mode {
            PlanModeArg::Paper => PlanMode::Paper,
            PlanModeArg::Compensated => PlanMode::Compensated,
        };
        let p =
            plan(params, d, s, mode).with_context(|| format!("cannot plan {d} m on {s} deg"))?;
        for w in &p.warnings {
            eprintln!("hopbench brake: plan warning: {w}");
        }
        spec_for_plan(&args.id, &p, &profile, args.decimation)
    } else {
        let omega = args.omega.context("--omega is required without --plan")?;
        let brake = match (args.brake_time, args.max_effort) {
            (Some(t), false) => BrakeMode::Ramp { time_s: t },
            (None, true) => BrakeMode::MaxEffort,
            _ => bail!("give --brake-time S or --max-effort"),
        };
        if args.slope.is_some() != args.distance.is_some() {
            bail!("--slope and --distance go together (to predict the landing)");
        }
        let mut spec = ExperimentSpec::new(args.id.clone(), omega, brake).with_profile(&profile);
        spec.decimation = args.decimation;
        spec.slope_deg = args.slope;
        spec.target_m = args.distance;
        spec
    };
    spec.validate()?;
    Ok(spec)
}

/// Runs the command.
pub fn run(args: Args, global: &Global) -> anyhow::Result<ExitCode> {
    let mut params = Params::load_or_default(global.robot.as_deref())?;
    args.mock.apply(&mut params)?;
    let spec = spec_of(&args, &params)?;
    if !(args.link_timeout.is_finite() && args.link_timeout > 0.0) {
        bail!("--link-timeout must be a positive number of seconds");
    }
    let mock_options = args.mock.options()?;
    let out = args.out.clone().unwrap_or_else(default_out);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    rt.block_on(async move {
        let shutdown = crate::shutdown::token()?;
        let opened = hopbench_bench::link::transport::open(
            &args.device,
            &params,
            mock_options,
            CancellationToken::new(),
        )
        .with_context(|| format!("cannot open device {}", args.device))?;
        let options = SessionOptions {
            link_silence: std::time::Duration::from_secs_f64(args.link_timeout),
            ..SessionOptions::default()
        };
        let mut session = tokio::select! {
            s = Session::connect(opened.stream, options) => s
                .with_context(|| format!("handshake with {} failed", opened.description))?,
            _ = shutdown.cancelled() => bail!("interrupted before the device answered"),
        };
        let config = device_config(
            &params,
            &args.controller,
            &session.info().facts(),
            spec.decimation,
        )?;
        session
            .configure_controller(config, args.controller.kind_name())
            .await
            .context("the device refused the controller configuration")?;
        let info = RecordingInfo {
            run: session.run_metadata(),
            robot_toml: params.to_toml_string(),
        };
        let mut recorder = Recorder::create(&out, &info)?;
        let result = run_experiment(&mut session, &spec, &mut recorder, &shutdown).await;
        // Whatever happened, finish the file before reporting.
        let finished = recorder.finish();
        let outcome = result?;
        let path = finished?;
        // The summary is the replay's: the same file through the same scoring.
        let replay_options = ReplayOptions {
            params: params.clone(),
            model: ModelChoice::ClosedForm,
            ..ReplayOptions::default()
        };
        let scored = match score_file(&path, &replay_options) {
            Ok(file) => file
                .experiments
                .into_iter()
                .find(|e| e.id == outcome.id)
                .ok_or_else(|| format!("experiment {} not found in the recording", outcome.id)),
            Err(e) => Err(e.to_string()),
        };
        report(
            &args,
            &opened.description,
            &session,
            &spec,
            &outcome,
            &path,
            &scored,
        )?;
        Ok(if shutdown.is_cancelled() {
            ExitCode::from(crate::shutdown::EXIT_INTERRUPTED)
        } else if outcome.outcome == Outcome::Aborted {
            ExitCode::from(EXIT_ABORTED)
        } else {
            ExitCode::SUCCESS
        })
    })
}

fn link_line(l: &LinkRecord) -> String {
    format!(
        "{} frames received, {} sent, rejected: {} bad CRC, {} bad COBS, {} undecodable, \
         {} oversize, {} wrong version; {} sequence gaps, {} telemetry dropped",
        l.frames_received,
        l.frames_sent,
        l.bad_crc,
        l.bad_cobs,
        l.undecodable,
        l.oversize,
        l.wrong_version,
        l.sequence_gaps,
        l.telemetry_dropped
    )
}

fn report(
    args: &Args,
    device: &str,
    session: &Session,
    spec: &ExperimentSpec,
    o: &ExperimentOutcome,
    path: &std::path::Path,
    scored: &Result<ExperimentResult, String>,
) -> anyhow::Result<()> {
    let info = session.info();
    // The landing is the replay's closed form, and only for a scored experiment.
    let landing = scored
        .as_ref()
        .ok()
        .filter(|r| r.verdict != hopbench_bench::replay::Verdict::Invalid)
        .and_then(|r| Some((r, r.closed_form?, r.measurement?)));
    if args.json {
        let hop_json = match landing {
            Some((r, l, m)) => serde_json::json!({
                "slope_deg": r.slope_deg,
                "omega_f_rad_s": m.omega_f_rad_s,
                "brake_time_s": m.brake_time_s,
                "launch_angle_deg": l.launch_angle_deg,
                "launch_speed_m_s": l.launch_speed_m_s,
                "distance_m": l.distance_m,
                "flight_time_s": l.flight_time_s,
                "target_m": r.target_m,
            }),
            None => serde_json::Value::Null,
        };
        let replay_json = match scored {
            Ok(r) => serde_json::json!({
                "verdict": r.verdict.as_str(),
                "reason": r.reason,
                "distance_m": r.distance_m,
                "rel_error": r.rel_error,
            }),
            Err(e) => serde_json::json!({ "verdict": null, "error": e }),
        };
        let v = serde_json::json!({
            "device": device,
            "firmware_version": info.firmware_version,
            "build_id": info.build_id,
            "device_id": info.device_id_hex(),
            "controller": args.controller.kind_name(),
            "spec": spec,
            "result": o,
            "hop": hop_json,
            "replay": replay_json,
            "recording": path,
        });
        outln!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let commanded = match spec.brake {
        BrakeMode::Ramp { time_s } => format!("commanded {time_s:.3} s"),
        BrakeMode::MaxEffort => "maximum effort".into(),
    };
    let opt = |x: Option<f64>, unit: &str, prec: usize| {
        x.map(|v| format!("{v:.prec$} {unit}"))
            .unwrap_or_else(|| "not measured".into())
    };
    outln!(
        "device          {device}: firmware {} ({}), id {}",
        info.firmware_version,
        info.build_id,
        info.device_id_hex()
    );
    outln!("controller      {}", args.controller.kind_name());
    match (&o.outcome, &o.reason) {
        (Outcome::Completed, _) => outln!("experiment      {}: completed", o.id),
        (_, r) => outln!(
            "experiment      {}: ABORTED: {}",
            o.id,
            r.as_deref().unwrap_or("no reason given")
        ),
    }
    outln!(
        "omega_f         {} (target {:.2} rad/s{})",
        opt(o.omega_f_rad_s, "rad/s", 2),
        spec.omega_rad_s,
        if o.settle_timeout {
            ", braked on the settle timeout"
        } else if o.settled {
            ""
        } else {
            ", did not settle"
        }
    );
    let planned = match (o.planned_brake_time_s, o.brake_time_vs_plan) {
        // A plan's own figure, other than the ramp commanded.
        (Some(p), Some(vs)) if spec.planned_brake_time_s.is_some() => {
            format!("; planned {p:.4} s, {:+.1} % against it", vs * 100.0)
        }
        (Some(_), Some(vs)) => format!("; {:+.1} % against it", vs * 100.0),
        _ => String::new(),
    };
    outln!(
        "braking time    {} ({commanded}{planned})",
        opt(o.braking_time_s, "s", 4)
    );
    if let Some(t) = &o.tracking {
        outln!(
            "tracking        {:.3} rad/s RMS, {:.3} rad/s peak error over {} brake samples",
            t.rms_error_rad_s,
            t.peak_error_rad_s,
            t.samples
        );
    }
    if let Some(why) = &o.not_measured {
        outln!("not measured    {why}");
    }
    outln!("peak current    {:.3} A", o.peak_current_a);
    outln!(
        "samples         {} recorded, {} lost (decimation {}), {:.3} s of device time",
        o.samples,
        o.samples_lost,
        spec.decimation,
        o.duration_s
    );
    outln!("link (host)     {}", link_line(&o.host_link));
    match &o.device_link {
        Some(l) => {
            outln!("link (device)   {}", link_line(l));
            outln!(
                "ticks (device)  {} overruns, longest {} µs of the {} µs period",
                l.tick_overruns,
                l.longest_tick_us,
                session.info().sample_time_us
            );
        }
        None => outln!("link (device)   not read (link lost)"),
    }
    match scored {
        Ok(r) => outln!(
            "verdict         {}{}",
            r.verdict.as_str(),
            r.reason
                .as_deref()
                .map(|why| format!(": {why}"))
                .unwrap_or_default()
        ),
        Err(e) => outln!("verdict         not scored: {e}"),
    }
    if let Some((r, l, _)) = landing {
        outln!(
            "hop             on {:.1} deg lands at {:.2} m{} (launch {:.2} deg at {:.4} m/s, flight {:.0} s)",
            r.slope_deg.unwrap_or(0.0),
            l.distance_m,
            r.target_m
                .map(|t| format!(" (target {t} m, error {:+.1} %)", (l.distance_m - t) / t * 100.0))
                .unwrap_or_default(),
            l.launch_angle_deg,
            l.launch_speed_m_s,
            l.flight_time_s
        );
    }
    outln!("recording       {}", path.display());
    Ok(())
}
