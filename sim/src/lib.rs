//! The mock device: the firmware library on a simulated bench, reachable through the
//! same framed bytes as the board (in process, on a PTY, or as a library).
#![warn(missing_docs)]

pub mod device;
pub mod faults;
pub mod plant;

pub use device::{
    Advertise, MockDevice, MockError, MockExit, MockOptions, MockSummary, TruthLog, TruthSample,
};
pub use faults::FaultConfig;
pub use plant::{MockParams, MockParamsError, Plant, PlantError};

use tokio::io::DuplexStream;
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use hopbench_model::params::Params;

/// Size of the in-process pipe between host and mock, bytes (like a PTY's buffer).
pub const IN_PROCESS_PIPE: usize = 64 * 1024;

/// Starts a mock device in this process and returns the host's end of the link
/// and the task serving it (its summary when the link ends).
pub fn spawn_in_process(
    params: &Params,
    options: MockOptions,
    shutdown: CancellationToken,
) -> Result<(DuplexStream, JoinHandle<MockSummary>), MockError> {
    let device = MockDevice::new(params, options)?;
    let (host, dev) = tokio::io::duplex(IN_PROCESS_PIPE);
    let task = tokio::spawn(device.serve(dev, shutdown));
    Ok((host, task))
}
