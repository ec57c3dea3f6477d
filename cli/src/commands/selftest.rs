//! `hopbench selftest`: commissioning checks of a bench, open loop first, recorded
//! to MCAP; prints each check as pass, fail (cause and fix) or skipped (why).
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use tokio_util::sync::CancellationToken;

use super::mock::MockArgs;
use super::Global;
use hopbench_bench::link::session::{Session, SessionOptions};
use hopbench_bench::link::transport::DeviceSpec;
use hopbench_bench::selftest::{self, Report, SelftestOptions};
use hopbench_model::params::Params;
use hopbench_recording::writer::{Recorder, RecordingInfo};

/// Exit status when a check failed (the report says which).
pub const EXIT_FAILED: u8 = 1;

/// Arguments of `hopbench selftest`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The device: auto (the single attached MKR1000), mock (in process) or a path.
    #[arg(long, value_name = "DEV", default_value = "auto")]
    pub device: DeviceSpec,
    /// Folder for the recording (`selftest.mcap`) and the report (`selftest.json`);
    /// default `selftest-<unix time>`.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Print the report as JSON (every check) instead of text.
    #[arg(long)]
    pub json: bool,
    /// Options of `--device mock`.
    #[command(flatten)]
    pub mock: MockArgs,
}

fn default_out() -> PathBuf {
    super::stamped_path("selftest-", "")
}

/// Runs the self-test and prints its report.
pub fn run(args: Args, global: &Global) -> anyhow::Result<ExitCode> {
    let mut params = Params::load_or_default(global.robot.as_deref())?;
    args.mock.apply(&mut params)?;
    let mock_options = args.mock.options()?;
    let out = args.out.clone().unwrap_or_else(default_out);
    std::fs::create_dir_all(&out)
        .with_context(|| format!("cannot create the folder {}", out.display()))?;
    let mcap = out.join("selftest.mcap");
    let json = out.join("selftest.json");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let (report, recording) = rt.block_on(async {
        let shutdown = crate::shutdown::token()?;
        let opened = hopbench_bench::link::transport::open(
            &args.device,
            &params,
            mock_options,
            CancellationToken::new(),
        )
        .with_context(|| format!("cannot open device {}", args.device))?;
        let connected = tokio::select! {
            s = Session::connect(opened.stream, SessionOptions::default()) => s,
            _ = shutdown.cancelled() => anyhow::bail!("interrupted before the device answered"),
        };
        let mut session = match connected {
            Ok(s) => s,
            Err(e) => return Ok((selftest::handshake_failed(&e), None)),
        };
        let info = RecordingInfo {
            run: session.run_metadata(),
            robot_toml: params.to_toml_string(),
        };
        let mut recorder = Recorder::create(&mcap, &info)?;
        let result = selftest::run(
            &mut session,
            &params,
            &SelftestOptions::default(),
            &mut recorder,
            &shutdown,
        )
        .await;
        // Whatever happened, finish the file before reporting.
        let finished = recorder.finish();
        let report = result.context("the self-test could not finish")?;
        let path = finished?;
        anyhow::Ok((report, Some(path)))
    })?;
    let text = serde_json::to_string_pretty(&report)?;
    std::fs::write(&json, format!("{text}\n"))
        .with_context(|| format!("cannot write {}", json.display()))?;
    print_report(&args, &report, recording.as_deref(), &json, &text);
    Ok(if report.passed {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(EXIT_FAILED)
    })
}

fn print_report(
    args: &Args,
    report: &Report,
    recording: Option<&std::path::Path>,
    json: &std::path::Path,
    json_text: &str,
) {
    if args.json {
        outln!("{json_text}");
        return;
    }
    outln!("hopbench selftest on {}", args.device);
    outln!("{report}");
    match recording {
        Some(p) => outln!("recording: {}", p.display()),
        None => outln!("recording: none (no session)"),
    }
    outln!("report: {}", json.display());
}
