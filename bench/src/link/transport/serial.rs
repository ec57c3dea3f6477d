//! Real serial ports: opening a device the way the MKR1000 needs, and finding it.
//!
//! The port is opened in raw mode (serialport's default on Unix), exclusively (a
//! second opener, such as ModemManager, is refused), with DTR asserted (Arduino CDC
//! stacks do not send until it is) and at [`BAUD`]: never 1200 baud, which resets a
//! SAMD board into its bootloader.
use serde::Serialize;
use tokio_serial::{SerialPort, SerialPortBuilderExt, SerialPortType, SerialStream};

use super::TransportError;

/// Arduino's USB vendor id (the MKR1000 enumerates with it).
pub const ARDUINO_VID: u16 = 0x2341;
/// Line rate requested. Native USB CDC ignores it; it only must not be 1200.
pub const BAUD: u32 = 115_200;

/// One serial port as `hopbench devices` lists it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct PortInfo {
    /// Device path, e.g. `/dev/ttyACM0`.
    pub path: String,
    /// USB vendor id, if the port is a USB device.
    pub vid: Option<u16>,
    /// USB product id, if the port is a USB device.
    pub pid: Option<u16>,
    /// USB serial number string, if any.
    pub serial_number: Option<String>,
    /// USB manufacturer string, if any.
    pub manufacturer: Option<String>,
    /// USB product string, if any.
    pub product: Option<String>,
}

impl PortInfo {
    /// Whether this port is an Arduino board (USB vendor id [`ARDUINO_VID`]).
    pub fn is_arduino(&self) -> bool {
        self.vid == Some(ARDUINO_VID)
    }
}

/// Every serial port the system reports, with USB ids where known (read from
/// sysfs; no libudev needed).
pub fn list_ports() -> Result<Vec<PortInfo>, TransportError> {
    let ports = tokio_serial::available_ports().map_err(TransportError::List)?;
    Ok(ports
        .into_iter()
        .map(|p| match p.port_type {
            SerialPortType::UsbPort(u) => PortInfo {
                path: p.port_name,
                vid: Some(u.vid),
                pid: Some(u.pid),
                serial_number: u.serial_number,
                manufacturer: u.manufacturer,
                product: u.product,
            },
            _ => PortInfo {
                path: p.port_name,
                vid: None,
                pid: None,
                serial_number: None,
                manufacturer: None,
                product: None,
            },
        })
        .collect())
}

/// Picks the single Arduino among `ports`, or says clearly why not.
pub fn choose_auto(ports: &[PortInfo]) -> Result<&PortInfo, TransportError> {
    let arduinos: Vec<&PortInfo> = ports.iter().filter(|p| p.is_arduino()).collect();
    match arduinos.as_slice() {
        [one] => Ok(one),
        [] => Err(TransportError::NoDevice {
            vid: ARDUINO_VID,
            seen: if ports.is_empty() {
                "none".into()
            } else {
                ports.iter().map(describe).collect::<Vec<_>>().join(", ")
            },
        }),
        several => Err(TransportError::SeveralDevices(
            several
                .iter()
                .map(|p| describe(p))
                .collect::<Vec<_>>()
                .join(", "),
        )),
    }
}

fn describe(p: &PortInfo) -> String {
    match (p.vid, p.pid) {
        (Some(v), Some(d)) => format!(
            "{} [{v:04x}:{d:04x}{}]",
            p.path,
            p.serial_number
                .as_deref()
                .map(|s| format!(" serial {s}"))
                .unwrap_or_default()
        ),
        _ => p.path.clone(),
    }
}

/// The path of the single attached MKR1000.
pub fn find_auto() -> Result<String, TransportError> {
    let ports = list_ports()?;
    choose_auto(&ports).map(|p| p.path.clone())
}

/// Opens `path` raw, exclusive, DTR asserted, at [`BAUD`]; input already queued by
/// the kernel (stale bytes from an earlier client) is discarded.
pub fn open(path: &str) -> Result<SerialStream, TransportError> {
    let err = |source| TransportError::Open {
        path: path.to_string(),
        source,
    };
    let mut port = tokio_serial::new(path, BAUD)
        .dtr_on_open(true)
        .open_native_async()
        .map_err(err)?;
    port.set_exclusive(true).map_err(err)?;
    // A PTY has no modem lines; asserting DTR fails there and is harmless.
    let _ = port.write_data_terminal_ready(true);
    port.clear(tokio_serial::ClearBuffer::Input).map_err(err)?;
    Ok(port)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn port(path: &str, vid: Option<u16>) -> PortInfo {
        PortInfo {
            path: path.into(),
            vid,
            pid: vid.map(|_| 0x804e),
            serial_number: Some("ABC".into()),
            manufacturer: None,
            product: None,
        }
    }

    #[test]
    fn auto_picks_the_single_arduino() {
        let ports = [
            port("/dev/ttyS0", None),
            port("/dev/ttyACM0", Some(ARDUINO_VID)),
        ];
        assert_eq!(choose_auto(&ports).unwrap().path, "/dev/ttyACM0");
    }

    #[test]
    fn auto_says_none_and_lists_what_it_saw() {
        let ports = [port("/dev/ttyUSB0", Some(0x0403))];
        let msg = choose_auto(&ports).unwrap_err().to_string();
        assert!(msg.contains("no Arduino MKR1000"), "{msg}");
        assert!(msg.contains("/dev/ttyUSB0 [0403:804e serial ABC]"), "{msg}");
        let msg = choose_auto(&[]).unwrap_err().to_string();
        assert!(msg.contains("ports seen: none"), "{msg}");
    }

    #[test]
    fn auto_refuses_several() {
        let ports = [
            port("/dev/ttyACM0", Some(ARDUINO_VID)),
            port("/dev/ttyACM1", Some(ARDUINO_VID)),
        ];
        let msg = choose_auto(&ports).unwrap_err().to_string();
        assert!(msg.contains("several") && msg.contains("ttyACM1"), "{msg}");
    }

    #[test]
    fn open_names_the_missing_port() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let _g = rt.enter();
        let msg = open("/dev/does-not-exist-hopbench")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("/dev/does-not-exist-hopbench"), "{msg}");
    }
}
