//! Byte-stream transports to a device: a real serial port, a pseudo-terminal, or
//! the in-process mock.
//!
//! Everything above this module sees one [`ByteStream`]: the session frames and
//! unframes bytes the same way whichever transport carries them.
use std::path::PathBuf;
use std::str::FromStr;

use tokio::io::{AsyncRead, AsyncWrite};

pub mod pty;
pub mod serial;

/// A bidirectional async byte stream (serial port, PTY master, in-process pipe).
pub trait ByteStream: AsyncRead + AsyncWrite + Unpin + Send {}
impl<T: AsyncRead + AsyncWrite + Unpin + Send> ByteStream for T {}

/// An owned, type-erased [`ByteStream`].
pub type BoxStream = Box<dyn ByteStream>;

/// Which device `--device` names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeviceSpec {
    /// The single attached MKR1000, found by its USB vendor id.
    Auto,
    /// The mock device, in this process.
    Mock,
    /// A serial device path (a USB CDC port or a PTY from `hopbench mock --pty`).
    Path(PathBuf),
}

impl FromStr for DeviceSpec {
    type Err = std::convert::Infallible;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(match s {
            "auto" => DeviceSpec::Auto,
            "mock" => DeviceSpec::Mock,
            path => DeviceSpec::Path(PathBuf::from(path)),
        })
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceSpec::Auto => f.write_str("auto"),
            DeviceSpec::Mock => f.write_str("mock"),
            DeviceSpec::Path(p) => write!(f, "{}", p.display()),
        }
    }
}

/// Why a transport could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// `auto` found no Arduino board.
    #[error(
        "no Arduino MKR1000 found (no serial port with USB vendor id {vid:#06x}); \
         ports seen: {seen}. Plug the board in or pass --device PATH"
    )]
    NoDevice {
        /// The vendor id searched for.
        vid: u16,
        /// The ports that were listed, for the message.
        seen: String,
    },
    /// `auto` found more than one candidate.
    #[error("several Arduino boards found ({0}); choose one with --device PATH")]
    SeveralDevices(String),
    /// Listing the serial ports failed.
    #[error("cannot list serial ports: {0}")]
    List(#[source] serialport::Error),
    /// Opening or configuring the port failed.
    #[error("cannot open serial port {path}: {source}")]
    Open {
        /// The port.
        path: String,
        /// The cause.
        #[source]
        source: serialport::Error,
    },
    /// Creating a pseudo-terminal failed.
    #[error("cannot create a pseudo-terminal: {0}")]
    Pty(#[source] serialport::Error),
}

/// Why `--device` could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// The serial side failed.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// The in-process mock could not start.
    #[error(transparent)]
    Mock(#[from] hopbench_sim::MockError),
    /// A device lent by the process holding it has lost its link (unplugged); that
    /// process reconnects it.
    #[error("the device's link has ended; it must be reconnected")]
    Ended,
}

/// An open link to a device.
pub struct Opened {
    /// The byte stream.
    pub stream: BoxStream,
    /// The in-process mock serving it, if `--device mock`.
    pub mock: Option<tokio::task::JoinHandle<hopbench_sim::MockSummary>>,
    /// What was opened, for messages (a path, or "mock").
    pub description: String,
}

/// Opens the device `spec` names. `mock` and `shutdown` configure and stop the
/// in-process mock (ignored for real ports). Must run inside a tokio runtime.
pub fn open(
    spec: &DeviceSpec,
    params: &hopbench_model::params::Params,
    mock: hopbench_sim::MockOptions,
    shutdown: tokio_util::sync::CancellationToken,
) -> Result<Opened, OpenError> {
    match spec {
        DeviceSpec::Mock => {
            let (stream, task) = hopbench_sim::spawn_in_process(params, mock, shutdown)?;
            Ok(Opened {
                stream: Box::new(stream),
                mock: Some(task),
                description: "mock (in process)".into(),
            })
        }
        DeviceSpec::Auto => {
            let path = serial::find_auto()?;
            let port = serial::open(&path)?;
            Ok(Opened {
                stream: Box::new(port),
                mock: None,
                description: path,
            })
        }
        DeviceSpec::Path(p) => {
            let path = p.to_string_lossy().into_owned();
            let port = serial::open(&path)?;
            Ok(Opened {
                stream: Box::new(port),
                mock: None,
                description: path,
            })
        }
    }
}
