//! A pseudo-terminal pair for serving the mock device to any serial client.
//!
//! The mock keeps the master (async) and also holds the slave open, so a client
//! closing its end is not an end of file for the mock: it serves one client after
//! another until stopped. The slave is raw and not exclusive, so a client can open
//! it by path (and then make it exclusive itself).
use tokio_serial::{SerialPort, SerialStream};

use super::TransportError;

/// The mock's side of a PTY pair.
pub struct PtyPair {
    /// The master: the mock reads host bytes from it and writes device bytes to it.
    pub master: SerialStream,
    /// The slave, held open so the pair outlives any one client.
    slave: SerialStream,
    path: String,
}

impl PtyPair {
    /// Opens a new pair.
    pub fn open() -> Result<Self, TransportError> {
        // The pair is made without TIOCEXCL or flock on the slave (whatever the
        // handle's `exclusive()` flag says), so a client can open it by path and take
        // the exclusive lock itself; `set_exclusive(false)` would take a shared flock
        // and lock every client out.
        let (master, slave) = SerialStream::pair().map_err(TransportError::Pty)?;
        let path = slave.name().ok_or_else(|| {
            TransportError::Pty(serialport::Error::new(
                serialport::ErrorKind::Unknown,
                "the pseudo-terminal has no slave name",
            ))
        })?;
        Ok(Self {
            master,
            slave,
            path,
        })
    }

    /// Path of the slave device (e.g. `/dev/pts/7`) for the client to open.
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Splits into the master stream and a guard keeping the slave open.
    pub fn into_parts(self) -> (SerialStream, SlaveGuard) {
        (self.master, SlaveGuard(self.slave))
    }
}

/// Keeps the slave side open; dropping it lets the client see a hang-up.
pub struct SlaveGuard(#[allow(dead_code)] SerialStream);

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    #[tokio::test]
    async fn bytes_cross_the_pair_both_ways() {
        let pty = PtyPair::open().unwrap();
        assert!(pty.path().starts_with("/dev/"), "{}", pty.path());
        let path = pty.path().to_string();
        let (mut master, _guard) = pty.into_parts();
        let mut client = crate::link::transport::serial::open(&path).unwrap();
        let second = crate::link::transport::serial::open(&path);
        assert!(second.is_err(), "the client holds the port exclusively");
        client.write_all(b"ping\0").await.unwrap();
        let mut buf = [0u8; 5];
        master.read_exact(&mut buf).await.unwrap();
        assert_eq!(&buf, b"ping\0");
        master.write_all(b"pong\0").await.unwrap();
        client.read_exact(&mut buf).await.unwrap();
        assert_eq!(&buf, b"pong\0");
    }
}
