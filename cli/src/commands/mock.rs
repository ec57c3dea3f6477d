//! `hopbench mock`: serve the simulated bench on a pseudo-terminal, so any serial
//! client (`hopbench brake --device /dev/pts/N`, a terminal program) can talk to it.
use std::io::Write;
use std::process::ExitCode;

use anyhow::Context;

use super::Global;
use hopbench_bench::link::transport::pty::PtyPair;
use hopbench_model::params::Params;
use hopbench_sim::{Advertise, FaultConfig, MockDevice, MockOptions};

/// Options of the mock device, shared by `hopbench mock` and `--device mock`.
#[derive(Debug, Clone, clap::Args)]
#[command(next_help_heading = "Mock device")]
pub struct MockArgs {
    /// Seed of the plant's noise (replaces `[mock] seed` of the robot file).
    #[arg(long, value_name = "N")]
    pub seed: Option<u64>,
    /// Pace the device to real time (default: flat out, the clock waiting for the
    /// link); a full transmit buffer then drops telemetry as the board does.
    #[arg(long)]
    pub realtime: bool,
    /// With --realtime: the device's transmit buffer, bytes (default the board's
    /// 1024). A large one paces the device by the wall clock without a busy host
    /// losing telemetry.
    #[arg(long, value_name = "BYTES", requires = "realtime")]
    pub tx_buffer: Option<usize>,
    /// Probability that a sent byte is corrupted (one bit flipped).
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    pub corrupt_rate: f64,
    /// Probability that a sent byte is dropped.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    pub drop_rate: f64,
    /// Probability that a sent frame is delayed by --delay-ms.
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    pub delay_rate: f64,
    /// Delay of a delayed frame, ms of wall time.
    #[arg(long, value_name = "MS", default_value_t = 20)]
    pub delay_ms: u64,
    /// Freeze the device after sending this many frames...
    #[arg(long, value_name = "N")]
    pub stall_after_frames: Option<u64>,
    /// ...for this long, ms of wall time.
    #[arg(long, value_name = "MS", default_value_t = 1000)]
    pub stall_ms: u64,
    /// Disconnect (pull the cable) after sending this many frames.
    #[arg(long, value_name = "N")]
    pub disconnect_after_frames: Option<u64>,
    /// Seed of the fault injector.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub fault_seed: u64,
    /// Claim this protocol version in the HelloAck (to test a mismatch).
    #[arg(long, value_name = "V")]
    pub advertise_version: Option<u16>,
    /// Claim this schema fingerprint in the HelloAck, hex (to test a mismatch).
    #[arg(long, value_name = "HEX", value_parser = parse_hex_u32)]
    pub advertise_fingerprint: Option<u32>,
    /// Duplicated frames, device resets and lost requests.
    #[command(flatten)]
    pub device_faults: DeviceFaultArgs,
    /// Wiring faults of the simulated bench.
    #[command(flatten)]
    pub wiring: WiringArgs,
}

/// Faults of the mock beyond damaged bytes: frames sent twice, the board rebooting,
/// one request's frames lost on their way to the device.
#[derive(Debug, Clone, clap::Args)]
#[command(next_help_heading = "Mock device faults")]
pub struct DeviceFaultArgs {
    /// Probability that a sent frame is sent twice (the host drops the copy by its
    /// sequence number and counts it in the recording's `duplicates`).
    #[arg(long, value_name = "P", default_value_t = 0.0)]
    pub duplicate_rate: f64,
    /// The device resets at this device time, ms since its clock started: sequence
    /// numbers restart, the handshake and configuration are gone, the motor coasts.
    #[arg(long, value_name = "MS")]
    pub reset_at_ms: Option<u64>,
    /// Lose every frame of this host request on its way to the device (e.g.
    /// `brake`; the names are the protocol's: hello, ping, configure, spin_up, brake,
    /// stop, emergency_stop, heartbeat, get_status, clear_fault, open_loop).
    #[arg(long, value_name = "REQUEST", value_parser = parse_request_name)]
    pub drop_request: Option<&'static str>,
}

fn parse_request_name(s: &str) -> Result<&'static str, String> {
    FaultConfig::request_name(s).map_err(|e| e.to_string())
}

/// Wiring and sensor faults of the simulated bench: the `[mock]` table's fields of
/// the same names, which they replace (what `hopbench selftest` must find). A wrong
/// encoder figure is the robot file's `[bench] encoder_counts_per_rev` instead.
#[derive(Debug, Clone, Default, clap::Args)]
#[command(next_help_heading = "Mock wiring faults")]
pub struct WiringArgs {
    /// Encoder channels A and B swapped: the count runs backwards.
    #[arg(long)]
    pub encoder_swapped: bool,
    /// The motor's leads swapped at the bridge (the current sensor on its lead with
    /// them): the wheel turns backwards under a forward voltage.
    #[arg(long)]
    pub motor_leads_swapped: bool,
    /// The current sensor fitted the wrong way round.
    #[arg(long)]
    pub current_sensor_reversed: bool,
    /// Residual offset of the current sensor, A (`[mock] current_offset_a`).
    #[arg(long, value_name = "A", allow_negative_numbers = true)]
    pub current_offset: Option<f64>,
    /// The simulated motor's K is the robot file's times this.
    #[arg(long, value_name = "F")]
    pub emf_constant_factor: Option<f64>,
    /// The simulated motor's R is the robot file's times this.
    #[arg(long, value_name = "F")]
    pub resistance_factor: Option<f64>,
}

impl WiringArgs {
    /// Sets the faults given in the robot parameters' `[mock]` table (creating it
    /// with the defaults if there is none) and checks the result; without any, leaves
    /// the parameters untouched.
    pub fn apply(&self, params: &mut Params) -> anyhow::Result<()> {
        let given = self.encoder_swapped
            || self.motor_leads_swapped
            || self.current_sensor_reversed
            || self.current_offset.is_some()
            || self.emf_constant_factor.is_some()
            || self.resistance_factor.is_some();
        if !given {
            // The robot parameters stay as they were (a stored robot file too).
            return Ok(());
        }
        let mock = params.mock.get_or_insert_with(Default::default);
        mock.encoder_swapped |= self.encoder_swapped;
        mock.motor_leads_swapped |= self.motor_leads_swapped;
        mock.current_sensor_reversed |= self.current_sensor_reversed;
        if let Some(a) = self.current_offset {
            mock.current_offset_a = a;
        }
        if let Some(f) = self.emf_constant_factor {
            mock.emf_constant_factor = f;
        }
        if let Some(f) = self.resistance_factor {
            mock.resistance_factor = f;
        }
        mock.validate()
            .context("a mock wiring option is out of range")?;
        Ok(())
    }
}

fn parse_hex_u32(s: &str) -> Result<u32, String> {
    let digits = s.trim_start_matches("0x").trim_start_matches("0X");
    u32::from_str_radix(digits, 16).map_err(|e| format!("not a 32-bit hex number: {e}"))
}

impl MockArgs {
    /// The mock's run options.
    pub fn options(&self) -> anyhow::Result<MockOptions> {
        let faults = FaultConfig {
            seed: self.fault_seed,
            drop_rate: self.drop_rate,
            corrupt_rate: self.corrupt_rate,
            delay_rate: self.delay_rate,
            delay_ms: self.delay_ms,
            stall_after_frames: self.stall_after_frames,
            stall_ms: self.stall_ms,
            disconnect_after_frames: self.disconnect_after_frames,
            duplicate_rate: self.device_faults.duplicate_rate,
            reset_at_ms: self.device_faults.reset_at_ms,
            drop_request: self.device_faults.drop_request,
        };
        faults.validate()?;
        Ok(MockOptions {
            realtime: self.realtime,
            tx_buffer: self.tx_buffer,
            faults,
            advertise: Advertise {
                protocol_version: self.advertise_version,
                schema_fingerprint: self.advertise_fingerprint,
            },
            ..MockOptions::default()
        })
    }

    /// Sets `--seed` as the seed of the robot parameters' `[mock]` table.
    pub fn apply_seed(&self, params: &mut Params) {
        if let Some(seed) = self.seed {
            params.set_mock_seed(seed);
        }
    }

    /// Sets `--seed` and the wiring faults in the robot parameters' `[mock]` table.
    pub fn apply(&self, params: &mut Params) -> anyhow::Result<()> {
        self.apply_seed(params);
        self.wiring.apply(params)
    }
}

/// Arguments of `hopbench mock`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Serve on a new pseudo-terminal and print its path (the only server kind;
    /// in-process use is `--device mock` of the other commands).
    #[arg(long)]
    pub pty: bool,
    /// Print the summary at exit as JSON.
    #[arg(long)]
    pub json: bool,
    /// Mock options.
    #[command(flatten)]
    pub mock: MockArgs,
}

/// Serves the mock until SIGINT/SIGTERM or the injected disconnect.
pub fn run(args: Args, global: &Global) -> anyhow::Result<ExitCode> {
    if !args.pty {
        anyhow::bail!(
            "nothing to serve: pass --pty to serve the mock on a pseudo-terminal \
             (other commands reach it in process with --device mock)"
        );
    }
    let mut params = Params::load_or_default(global.robot.as_deref())?;
    args.mock.apply(&mut params)?;
    let options = args.mock.options()?;
    let device = MockDevice::new(&params, options)?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    rt.block_on(async move {
        let pty = PtyPair::open()?;
        let path = pty.path().to_string();
        let (master, guard) = pty.into_parts();
        let mut out = std::io::stdout().lock();
        writeln!(out, "{path}")?;
        out.flush()?;
        drop(out);
        let shutdown = crate::shutdown::token()?;
        let summary = device.serve(master, shutdown).await;
        drop(guard);
        if args.json {
            eprintln!("{}", serde_json::to_string(&summary)?);
        } else {
            eprintln!(
                "hopbench mock: {:?} after {} ticks ({:.3} s of device time); \
                 {} frames sent, {} received, {} rejected; injected {} corrupted and {} dropped bytes, \
                 {} duplicated frames, {} resets, {} lost requests",
                summary.exit,
                summary.ticks,
                summary.time_us as f64 * 1e-6,
                summary.link.frames_sent,
                summary.link.frames_received,
                summary.link.rejected(),
                summary.faults.bytes_corrupted,
                summary.faults.bytes_dropped,
                summary.faults.frames_duplicated,
                summary.faults.resets,
                summary.faults.requests_dropped
            );
        }
        Ok(ExitCode::SUCCESS)
    })
}
