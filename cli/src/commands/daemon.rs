//! `hopbench daemon`: the long-lived bench process (see `bench/API.md`), and the
//! connection options its clients share.
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use super::Global;
use hopbench_bench::link::transport::DeviceSpec;
use hopbench_daemon::client::{Client, Endpoint};
use hopbench_daemon::{exec, paths, run};

/// Arguments of `hopbench daemon`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Device: `auto` (the attached MKR1000), `mock` (in process) or a serial path.
    #[arg(long, default_value = "auto")]
    pub device: DeviceSpec,
    /// Data folder: queue, job recordings and journals.
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// API socket (default `$XDG_RUNTIME_DIR/hopbench/daemon.sock`, else in the data folder).
    #[arg(long, value_name = "PATH")]
    pub socket: Option<PathBuf>,
    /// Also serve the API on this TCP address (off loopback only with --token).
    #[arg(long, value_name = "ADDR")]
    pub listen: Option<SocketAddr>,
    /// Token TCP clients must present.
    #[arg(long)]
    pub token: Option<String>,
    /// Serve the Foxglove live view on this loopback address (e.g. 127.0.0.1:8765).
    #[arg(long, value_name = "ADDR")]
    pub foxglove: Option<SocketAddr>,
    /// Wiring faults of `--device mock`.
    #[command(flatten)]
    pub wiring: super::mock::WiringArgs,
}

/// How clients find the daemon.
#[derive(Debug, Clone, clap::Args)]
pub struct ConnectArgs {
    /// The daemon's socket (default: as the daemon resolves it).
    #[arg(long, value_name = "PATH")]
    pub socket: Option<PathBuf>,
    /// The daemon's data folder, when its socket lives there.
    #[arg(long, value_name = "DIR")]
    pub data: Option<PathBuf>,
    /// Connect over TCP instead (`host:port` of the daemon's --listen).
    #[arg(long, value_name = "ADDR")]
    pub tcp: Option<String>,
    /// Token for the TCP listener.
    #[arg(long)]
    pub token: Option<String>,
}

impl ConnectArgs {
    /// Where to connect.
    pub fn endpoint(&self) -> anyhow::Result<Endpoint> {
        if let Some(addr) = &self.tcp {
            return Ok(Endpoint::Tcp {
                addr: addr.clone(),
                token: self.token.clone(),
            });
        }
        let data = paths::data_dir(self.data.as_deref())?;
        Ok(Endpoint::Unix(paths::socket_path(
            self.socket.as_deref(),
            &data,
        )))
    }

    /// Connects, saying clearly when no daemon runs.
    pub async fn connect(&self) -> anyhow::Result<Client> {
        Ok(Client::connect(&self.endpoint()?).await?)
    }
}

/// A runtime for a client command.
pub fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")
}

/// Runs the daemon until SIGTERM or SIGINT.
pub fn run(args: Args, global: &Global) -> anyhow::Result<ExitCode> {
    let mut config = run::DaemonConfig::new(args.device.clone());
    config.data_dir = args.data;
    config.socket = args.socket;
    config.listen = args.listen;
    config.token = args.token;
    config.foxglove = args.foxglove;
    config.robot = global.robot.clone();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    let mock: Option<hopbench_daemon::device::MockOpener> = match args.device {
        DeviceSpec::Mock => {
            let mut params =
                hopbench_model::params::Params::load_or_default(global.robot.as_deref())?;
            args.wiring.apply(&mut params)?;
            Some(Box::new(move || {
                hopbench_sim::spawn_in_process(
                    &params,
                    hopbench_sim::MockOptions::default(),
                    tokio_util::sync::CancellationToken::new(),
                )
                .map(|(stream, _task)| {
                    Box::new(stream) as hopbench_bench::link::transport::BoxStream
                })
                .map_err(hopbench_bench::link::transport::OpenError::from)
            }))
        }
        _ => None,
    };
    let shutdown = crate::shutdown::token()?;
    rt.block_on(run::run(
        config,
        exec::library(global.robot.clone()),
        mock,
        shutdown,
        |s| {
            eprintln!(
                "hopbench daemon: device {}, socket {}, data {}{}{}",
                args.device,
                s.socket.display(),
                s.data_dir.display(),
                s.listen
                    .map(|a| format!(", api on tcp {a}"))
                    .unwrap_or_default(),
                s.foxglove
                    .map(|a| format!(", Foxglove live view ws://{a}"))
                    .unwrap_or_default(),
            );
        },
    ))?;
    eprintln!("hopbench daemon: stopped; queue saved");
    Ok(ExitCode::SUCCESS)
}
