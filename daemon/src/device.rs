//! The daemon's hold on the device: opening it, the handshake (through the same
//! [`Session`] as the one-shot commands), and reconnecting with backoff after an
//! unplug.
//!
//! A USB board is followed by what it is, not where it was: the first connection
//! records its VID/PID and USB serial number, and every reconnection looks for the
//! port with that identity, whatever /dev path it came back on. A port without USB
//! identity (a PTY from `hopbench mock --pty`, a udev symlink) is reopened by its path.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use tokio_util::sync::CancellationToken;

use super::api::DeviceState;
use super::lock::{LockError, LockFile};
use super::paths;
use super::state::Shared;
use super::tap::{Tap, TapWatch, TappedStream};
use hopbench_bench::link::session::{Session, SessionError, SessionOptions};
use hopbench_bench::link::transport::serial::{self, PortInfo};
use hopbench_bench::link::transport::{BoxStream, DeviceSpec, OpenError, TransportError};

/// First wait before a reconnection attempt.
pub const BACKOFF_MIN: Duration = Duration::from_millis(100);
/// Longest wait between reconnection attempts.
pub const BACKOFF_MAX: Duration = Duration::from_secs(5);

/// What identifies a USB board across unplugs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UsbIdentity {
    /// USB vendor id.
    pub vid: u16,
    /// USB product id.
    pub pid: u16,
    /// USB serial number.
    pub serial: String,
}

impl UsbIdentity {
    /// The identity of a listed port, if it is a USB port with a serial number.
    pub fn of(port: &PortInfo) -> Option<Self> {
        Some(Self {
            vid: port.vid?,
            pid: port.pid?,
            serial: port.serial_number.clone()?,
        })
    }

    /// The port among `ports` with this identity.
    pub fn find<'a>(&self, ports: &'a [PortInfo]) -> Option<&'a PortInfo> {
        ports
            .iter()
            .find(|p| UsbIdentity::of(p).as_ref() == Some(self))
    }
}

/// Errors of connecting to the device.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// The transport could not be opened.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// The handshake failed.
    #[error("handshake failed: {0}")]
    Session(#[from] SessionError),
    /// The board with the remembered identity is not attached.
    #[error("the board {vid:04x}:{pid:04x} serial {serial} is not attached")]
    Gone {
        /// USB vendor id.
        vid: u16,
        /// USB product id.
        pid: u16,
        /// USB serial number.
        serial: String,
    },
    /// The in-process mock could not be started.
    #[error("cannot start the mock device: {0}")]
    Mock(#[source] OpenError),
    /// `--device mock` in a daemon started without a mock.
    #[error("no mock device in this build")]
    NoMock,
}

/// Opens the in-process mock device (the daemon's `--device mock`).
pub type MockOpener = Box<dyn Fn() -> Result<BoxStream, OpenError> + Send + Sync>;

/// An open, handshaken device.
pub struct Connected {
    /// The session the jobs run on.
    pub session: Session,
    /// The tap on its stream (live feed, link health, emergency stop).
    pub tap: Arc<Tap>,
    /// The port in use.
    pub port: String,
}

/// Opens and reopens the device.
pub struct DeviceManager {
    spec: DeviceSpec,
    identity: Option<UsbIdentity>,
    shared: Arc<Shared>,
    options: SessionOptions,
    mock: Option<MockOpener>,
    lost: bool,
    _lock: Option<LockFile>,
}

fn lock_key(spec: &DeviceSpec, identity: Option<&UsbIdentity>) -> Option<String> {
    if let Some(id) = identity {
        return Some(format!("usb-{:04x}-{:04x}-{}", id.vid, id.pid, id.serial));
    }
    match spec {
        DeviceSpec::Mock => None,
        DeviceSpec::Auto => Some("auto".into()),
        // A port without USB identity is locked by the name it is reached by, not
        // by where that name points now: a symlink (udev's, or a PTY mock's) follows
        // the device across replugs, and the /dev/pts number behind it is reused by
        // others. A second opener by another name is still stopped by the port's
        // exclusive open.
        DeviceSpec::Path(p) => Some(
            std::path::absolute(p)
                .unwrap_or_else(|_| p.clone())
                .display()
                .to_string(),
        ),
    }
}

fn identity_of_path(path: &Path) -> Option<UsbIdentity> {
    let real: PathBuf = std::fs::canonicalize(path).ok()?;
    let ports = serial::list_ports().ok()?;
    ports.iter().find_map(|p| {
        let same = std::fs::canonicalize(&p.path).ok()? == real;
        if same {
            UsbIdentity::of(p)
        } else {
            None
        }
    })
}

impl DeviceManager {
    /// A manager for `spec`. Takes the device's lock first, so that a second daemon
    /// on the same board (or PTY) is refused with a clear message.
    pub fn new(
        spec: DeviceSpec,
        shared: Arc<Shared>,
        options: SessionOptions,
        mock: Option<MockOpener>,
    ) -> Result<Self, LockError> {
        let identity = match &spec {
            DeviceSpec::Path(p) => identity_of_path(p),
            DeviceSpec::Auto => serial::list_ports()
                .ok()
                .and_then(|ports| serial::choose_auto(&ports).ok().and_then(UsbIdentity::of)),
            DeviceSpec::Mock => None,
        };
        let lock = match lock_key(&spec, identity.as_ref()) {
            Some(key) => {
                let dir = paths::lock_dir();
                paths::ensure_private_dir(&dir).map_err(|e| LockError::Io {
                    path: dir.clone(),
                    source: std::io::Error::other(e.to_string()),
                })?;
                Some(LockFile::try_acquire(
                    &dir.join(paths::lock_name(&key)),
                    &format!("the device {key}"),
                )?)
            }
            None => None,
        };
        if let Some(id) = &identity {
            shared.with_device(|d| d.usb_serial = Some(id.serial.clone()));
        }
        Ok(Self {
            spec,
            identity,
            shared,
            options,
            mock,
            lost: false,
            _lock: lock,
        })
    }

    /// Opens the device's stream, untapped, and names the port it was found on.
    pub fn open(&mut self) -> Result<(BoxStream, String), DeviceError> {
        match &self.spec {
            DeviceSpec::Mock => {
                let open = self.mock.as_ref().ok_or(DeviceError::NoMock)?;
                Ok((open().map_err(DeviceError::Mock)?, "mock".into()))
            }
            DeviceSpec::Auto | DeviceSpec::Path(_) if self.identity.is_some() => {
                let id = self.identity.clone().expect("checked");
                let ports = serial::list_ports()?;
                let port = id.find(&ports).ok_or(DeviceError::Gone {
                    vid: id.vid,
                    pid: id.pid,
                    serial: id.serial.clone(),
                })?;
                Ok((Box::new(serial::open(&port.path)?), port.path.clone()))
            }
            DeviceSpec::Auto => {
                let ports = serial::list_ports()?;
                let port = serial::choose_auto(&ports)?.clone();
                self.identity = UsbIdentity::of(&port);
                Ok((Box::new(serial::open(&port.path)?), port.path))
            }
            DeviceSpec::Path(p) => {
                let path = p.display().to_string();
                Ok((Box::new(serial::open(&path)?), path))
            }
        }
    }

    /// What `--device` named.
    pub fn spec(&self) -> &DeviceSpec {
        &self.spec
    }

    /// The device's limits from its last handshake, if it ever connected.
    pub fn limits(&self) -> Option<hopbench_protocol::Limits> {
        self.shared.device_limits()
    }

    /// Opens the device without a session: the tapped stream (its bytes feed the live
    /// view and link health, and it carries the emergency stop), its tap and its port.
    pub fn open_tapped(&mut self) -> Result<(TappedStream, Arc<Tap>, String), DeviceError> {
        let (stream, port) = self.open()?;
        let tap = Tap::new(self.shared.clone());
        let tapped = tap.wrap(stream);
        self.shared.set_emergency_line(Some(tap.clone()));
        Ok((tapped, tap, port))
    }

    /// A watch that puts a tap of its own on every link a campaign or traverse opens
    /// (the lent device's, or each fresh mock's); it is the emergency line from now
    /// on, until the next connection.
    pub fn link_watch(&self) -> Arc<TapWatch> {
        let watch = TapWatch::new(self.shared.clone());
        self.shared.set_emergency_line(Some(watch.clone()));
        watch
    }

    /// Opens the device and runs the handshake once.
    pub async fn try_connect(&mut self) -> Result<Connected, DeviceError> {
        let (stream, port) = self.open()?;
        let tap = Tap::new(self.shared.clone());
        let session = Session::connect(Box::new(tap.wrap(stream)), self.options.clone()).await?;
        tap.set_epoch(session.epoch_ns());
        let info = session.info().clone();
        self.shared.set_device_limits(info.limits);
        let reconnect = std::mem::take(&mut self.lost);
        let serial = self.identity.as_ref().map(|i| i.serial.clone());
        self.shared.with_device(|d| {
            d.state = DeviceState::Connected;
            d.port = Some(port.clone());
            d.usb_serial = serial;
            d.firmware_version = Some(info.firmware_version.clone());
            d.build_id = Some(info.build_id.clone());
            d.device_id = Some(info.device_id_hex());
            d.protocol_version = Some(info.protocol_version);
            d.last_error = None;
            if reconnect {
                d.reconnects += 1;
            }
        });
        self.shared.set_emergency_line(Some(tap.clone()));
        self.shared.wake.notify_one();
        Ok(Connected { session, tap, port })
    }

    /// Connects, retrying with exponential backoff until it works or `stop` fires.
    pub async fn connect(&mut self, stop: &CancellationToken) -> Option<Connected> {
        let mut wait = BACKOFF_MIN;
        loop {
            match self.try_connect().await {
                Ok(c) => return Some(c),
                Err(e) => {
                    self.mark_disconnected(Some(e.to_string()));
                    // A protocol mismatch will not heal by retrying fast.
                    if matches!(
                        e,
                        DeviceError::Session(SessionError::VersionMismatch { .. })
                    ) {
                        wait = BACKOFF_MAX;
                    }
                }
            }
            tokio::select! {
                _ = tokio::time::sleep(wait) => {}
                _ = stop.cancelled() => return None,
            }
            wait = (wait * 2).min(BACKOFF_MAX);
        }
    }

    /// Records that the device is gone (and why); the next connection counts as a
    /// reconnection.
    pub fn mark_disconnected(&mut self, error: Option<String>) {
        self.lost = true;
        self.shared.set_emergency_line(None);
        self.shared.with_device(|d| {
            d.state = DeviceState::Disconnected;
            d.port = None;
            if error.is_some() {
                d.last_error = error;
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn port(path: &str, serial: Option<&str>) -> PortInfo {
        PortInfo {
            path: path.into(),
            vid: Some(0x2341),
            pid: Some(0x804e),
            serial_number: serial.map(str::to_string),
            manufacturer: None,
            product: None,
        }
    }

    #[test]
    fn a_board_is_found_by_its_serial_on_whatever_path_it_returns() {
        let id = UsbIdentity::of(&port("/dev/ttyACM0", Some("ABC"))).unwrap();
        let after_replug = [
            port("/dev/ttyACM0", Some("XYZ")),
            port("/dev/ttyACM1", Some("ABC")),
        ];
        assert_eq!(id.find(&after_replug).unwrap().path, "/dev/ttyACM1");
        assert!(id.find(&[port("/dev/ttyACM0", Some("XYZ"))]).is_none());
        assert!(UsbIdentity::of(&port("/dev/pts/3", None)).is_none());
    }

    #[test]
    fn lock_keys_follow_the_board_or_the_name_of_the_port() {
        let id = UsbIdentity {
            vid: 0x2341,
            pid: 0x804e,
            serial: "ABC".into(),
        };
        assert_eq!(
            lock_key(&DeviceSpec::Auto, Some(&id)).unwrap(),
            "usb-2341-804e-ABC"
        );
        assert_eq!(lock_key(&DeviceSpec::Mock, None), None);
        let dir = tempfile::tempdir().unwrap();
        let link = dir.path().join("link");
        std::os::unix::fs::symlink("/dev/pts/7", &link).unwrap();
        // The name, not the PTY it points at now.
        assert_eq!(
            lock_key(&DeviceSpec::Path(link.clone()), None).unwrap(),
            link.display().to_string()
        );
        assert_ne!(
            lock_key(&DeviceSpec::Path(link), None),
            lock_key(&DeviceSpec::Path("/dev/pts/7".into()), None)
        );
    }
}
