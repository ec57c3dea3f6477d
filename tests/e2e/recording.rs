//! Recording end to end over a real pseudo-terminal: `hopbench mock --pty` serves
//! the simulated bench, `hopbench brake --device /dev/pts/N` runs and records.
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Stdio};

use std::time::{Duration, Instant};

use hopbench_recording::reader::RecordItem;
use hopbench_recording::Phase;
use serde_json::Value;

use crate::common::{hopbench, scratch_dir, stderr, stdout};

/// A running `hopbench mock --pty`; killed when dropped.
struct Mock {
    child: Child,
    path: String,
}

impl Mock {
    fn start(extra: &[&str]) -> Mock {
        let mut child = hopbench()
            .args(["mock", "--pty"])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start hopbench mock");
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .expect("read the PTY path");
        let path = line.trim().to_string();
        assert!(path.starts_with("/dev/"), "mock printed {line:?}");
        Mock { child, path }
    }
}

impl Drop for Mock {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Messages of one topic as JSON, with the file's schemas and metadata.
pub(crate) struct Recording {
    topics: Vec<(String, Value)>,
    schemas: Vec<(String, String, Value)>,
    pub(crate) metadata: Vec<mcap::records::Metadata>,
}

pub(crate) fn read_recording(path: &Path) -> Recording {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut topics = Vec::new();
    let mut schemas = Vec::new();
    for m in mcap::MessageStream::new(&bytes).expect("a valid MCAP file") {
        let m = m.expect("a readable message");
        assert_eq!(m.channel.message_encoding, "json");
        let s = m
            .channel
            .schema
            .as_ref()
            .expect("every channel has a schema");
        if !schemas
            .iter()
            .any(|(t, _, _): &(String, String, Value)| t == &m.channel.topic)
        {
            assert_eq!(s.encoding, "jsonschema");
            let doc: Value = serde_json::from_slice(&s.data).expect("schema is JSON");
            schemas.push((m.channel.topic.clone(), s.name.clone(), doc));
        }
        topics.push((
            m.channel.topic.clone(),
            serde_json::from_slice(&m.data).expect("message is JSON"),
        ));
    }
    let mut metadata = Vec::new();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a summary section");
    for idx in &summary.metadata_indexes {
        metadata.push(mcap::read::metadata(&bytes, idx).unwrap());
    }
    Recording {
        topics,
        schemas,
        metadata,
    }
}

impl Recording {
    /// The messages of `topic`, in file order.
    pub(crate) fn of(&self, topic: &str) -> Vec<&Value> {
        self.topics
            .iter()
            .filter(|(t, _)| t == topic)
            .map(|(_, v)| v)
            .collect()
    }
}

fn brake(device: &str, out: &Path, extra: &[&str]) -> std::process::Output {
    hopbench()
        .args(["brake", "--device", device, "--json", "--out"])
        .arg(out)
        .args(extra)
        .output()
        .expect("run hopbench brake")
}

#[test]
fn a_brake_over_a_pty_records_every_sample_with_metadata_and_schemas() {
    let mock = Mock::start(&["--seed", "5"]);
    let dir = scratch_dir("recording-pty");
    let out = dir.join("brake.mcap");
    let o = brake(
        &mock.path,
        &out,
        &[
            "--omega",
            "250",
            "--brake-time",
            "0.2",
            "--decimation",
            "4",
            "--slope",
            "10",
            "--distance",
            "50",
        ],
    );
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let v: Value = serde_json::from_str(&stdout(&o)).expect("JSON result");
    let r = &v["result"];
    assert_eq!(r["outcome"], "completed");
    let omega_f = r["omega_f_rad_s"].as_f64().unwrap();
    assert!((omega_f - 250.0).abs() < 10.0, "{omega_f}");
    assert!(r["braking_time_s"].as_f64().unwrap() > 0.1);
    assert!(r["peak_current_a"].as_f64().unwrap() > 0.0);
    assert!(
        v["hop"]["distance_m"].as_f64().unwrap() > 0.0,
        "{}",
        v["hop"]
    );
    assert!(!dir.join("brake.mcap.partial").exists());

    let rec = read_recording(&out);
    let samples = rec.of("/telemetry");
    let idx: Vec<u64> = samples
        .iter()
        .map(|s| s["index"].as_u64().unwrap())
        .collect();
    assert!(
        idx.windows(2).all(|p| p[1] == p[0] + 4),
        "contiguous at decimation 4"
    );
    assert_eq!(samples.len() as u64, r["samples"].as_u64().unwrap());
    let t0 = samples[0]["time_us"].as_u64().unwrap();
    let t1 = samples.last().unwrap()["time_us"].as_u64().unwrap();
    assert_eq!(
        (t1 - t0) / (4 * 500) + 1,
        samples.len() as u64,
        "count matches duration"
    );
    assert_eq!(r["samples_lost"], 0);
    let phases: Vec<&str> = samples
        .iter()
        .map(|s| s["phase"].as_str().unwrap())
        .collect();
    for p in ["spin_up", "hold", "brake"] {
        assert!(phases.contains(&p), "phase {p} recorded");
    }
    let exp = rec.of("/experiment");
    assert_eq!(exp.len(), 2);
    assert_eq!(exp[0]["kind"], "start");
    assert_eq!(exp[0]["omega_target_rad_s"], 250.0);
    assert_eq!(exp[1]["kind"], "end");
    assert!(!rec.of("/events").is_empty());
    assert!(!rec.of("/link").is_empty());
    let mut topics: Vec<&str> = rec.schemas.iter().map(|(t, _, _)| t.as_str()).collect();
    topics.sort();
    assert_eq!(topics, ["/events", "/experiment", "/link", "/telemetry"]);
    for (_, name, doc) in &rec.schemas {
        assert_eq!(doc["title"].as_str(), Some(name.as_str()));
    }
    let run = rec
        .metadata
        .iter()
        .find(|m| m.name == "hopbench.run")
        .expect("run metadata");
    for key in [
        "host_version",
        "firmware_version",
        "build_id",
        "device_id",
        "protocol_version",
        "schema_fingerprint",
        "controller",
        "controller_kind",
        "controller_gains",
    ] {
        assert!(run.metadata.contains_key(key), "hopbench.run lacks {key}");
    }
    let fp = format!("{:#010x}", hopbench_protocol::SCHEMA_FINGERPRINT);
    assert_eq!(run.metadata["schema_fingerprint"], fp);
    // `brake` flies the bench's default controller, named with its gains.
    assert_eq!(run.metadata["controller_kind"], "state-feedback");
    let gains: Value = serde_json::from_str(&run.metadata["controller_gains"]).unwrap();
    for key in ["k1", "k2", "g", "ki"] {
        assert!(gains[key].is_number(), "{gains}");
    }
    assert_eq!(gains["ki"], 0.0);
    let robot = rec
        .metadata
        .iter()
        .find(|m| m.name == "hopbench.robot")
        .expect("robot metadata");
    assert!(robot.metadata["toml"].contains("resistance_ohm"));
}

#[test]
fn injected_corruption_is_counted_and_survived() {
    let mock = Mock::start(&["--corrupt-rate", "0.0005", "--fault-seed", "11"]);
    let dir = scratch_dir("recording-corrupt");
    let out = dir.join("c.mcap");
    let o = brake(&mock.path, &out, &["--omega", "300", "--brake-time", "0.3"]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    let r = &v["result"];
    assert_eq!(r["outcome"], "completed");
    let host = &r["host_link"];
    let rejected = host["bad_crc"].as_u64().unwrap() + host["bad_cobs"].as_u64().unwrap();
    assert!(rejected > 0, "{host}");
    let lost = r["samples_lost"].as_u64().unwrap();
    assert!(lost > 0, "lost samples are reported");
    let rec = read_recording(&out);
    assert_eq!(
        rec.of("/telemetry").len() as u64,
        r["samples"].as_u64().unwrap()
    );
    let end = rec.of("/experiment")[1];
    assert_eq!(end["samples_lost"].as_u64().unwrap(), lost);
}

#[test]
fn an_unplug_mid_brake_aborts_the_experiment_and_leaves_a_readable_file() {
    // Eight samples a frame (250 frames per second of device time), counted from
    // the host's first byte: handshake, a 0.15 s ramp, the hold and the settling
    // take under 200 frames, the 2 s brake another 500, so the cable is pulled
    // mid-brake (a PTY loses the bytes still in flight when its master closes).
    let mut mock = Mock::start(&["--disconnect-after-frames", "400"]);
    let dir = scratch_dir("recording-unplug");
    let out = dir.join("u.mcap");
    let o = brake(
        &mock.path,
        &out,
        &[
            "--omega",
            "300",
            "--brake-time",
            "2.0",
            "--hold",
            "0.1",
            "--ramp",
            "2000",
            "--settle-tolerance",
            "9",
        ],
    );
    assert_eq!(o.status.code(), Some(1), "{}\n{}", stdout(&o), stderr(&o));
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    let r = &v["result"];
    assert_eq!(r["outcome"], "aborted");
    assert!(
        r["reason"].as_str().unwrap().contains("link lost"),
        "{}",
        r["reason"]
    );
    let rec = read_recording(&out);
    let samples = rec.of("/telemetry");
    assert!(samples.len() > 100);
    let last = samples.last().unwrap();
    assert_eq!(last["phase"], "brake", "the cable was pulled mid-brake");
    assert_eq!(samples.len() as u64, r["samples"].as_u64().unwrap());
    assert_eq!(rec.of("/experiment")[1]["outcome"], "aborted");
    let status = mock.child.wait().unwrap();
    assert!(status.success(), "the mock ends by itself after the unplug");
}

#[test]
fn a_device_of_another_protocol_version_is_refused_by_name() {
    let mock = Mock::start(&[
        "--advertise-version",
        "7",
        "--advertise-fingerprint",
        "0x12345678",
    ]);
    let dir = scratch_dir("recording-version");
    let out = dir.join("v.mcap");
    let o = brake(&mock.path, &out, &["--omega", "200", "--brake-time", "0.2"]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert!(
        err.contains("protocol version 7") && err.contains("0x12345678"),
        "{err}"
    );
    assert!(
        err.contains(&format!(
            "speaks version {}",
            hopbench_protocol::PROTOCOL_VERSION
        )),
        "{err}"
    );
    assert!(!out.exists(), "nothing recorded for a refused device");
}

#[test]
fn brake_refuses_bad_numbers_before_opening_anything() {
    let o = hopbench()
        .args([
            "brake",
            "--device",
            "/dev/does-not-exist",
            "--omega",
            "-5",
            "--brake-time",
            "0.2",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("omega"), "{}", stderr(&o));
    let o = hopbench()
        .args([
            "brake",
            "--device",
            "/dev/does-not-exist",
            "--omega",
            "100",
            "--brake-time",
            "0.2",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("/dev/does-not-exist"), "{}", stderr(&o));
}

#[test]
fn devices_lists_ports_as_json() {
    let o = hopbench().args(["devices", "--json"]).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    let ports = v.as_array().expect("a JSON array of ports");
    // The same ports as the table, each with its USB fields (null when not USB).
    let table = hopbench().args(["devices"]).output().unwrap();
    assert!(table.status.success(), "{}", stderr(&table));
    let table = stdout(&table);
    let rows: Vec<&str> = table
        .lines()
        .skip(1)
        .filter_map(|l| l.split_whitespace().next())
        .collect();
    if ports.is_empty() {
        assert_eq!(table.trim(), "no serial ports found");
    } else {
        let paths: Vec<&str> = ports.iter().map(|p| p["path"].as_str().unwrap()).collect();
        assert_eq!(paths, rows, "JSON and table list the same ports");
    }
    for p in ports {
        let mut fields: Vec<&str> = p.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        fields.sort_unstable();
        assert_eq!(
            fields,
            [
                "manufacturer",
                "path",
                "pid",
                "product",
                "serial_number",
                "vid"
            ],
            "{p}"
        );
        for id in ["vid", "pid"] {
            assert!(
                p[id].is_null() || p[id].as_u64().is_some_and(|n| n <= 0xffff),
                "{p}"
            );
        }
        assert_eq!(p["vid"].is_null(), p["pid"].is_null(), "{p}");
    }
}

#[test]
fn sigterm_stops_the_motor_finishes_the_file_and_exits_non_zero() {
    // Paced to real time, so the experiment is still holding when the signal comes.
    let mock = Mock::start(&["--realtime"]);
    let dir = scratch_dir("recording-sigterm");
    let out = dir.join("s.mcap");
    let child = hopbench()
        .args([
            "brake", "--device", &mock.path, "--json", "--hold", "30", "--out",
        ])
        .arg(&out)
        .args(["--omega", "200", "--brake-time", "0.2"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The signal comes once the recording holds a sample of the hold: the motor
    // is at speed, and the 30 s hold in real time cannot end before the signal.
    let partial = hopbench_recording::writer::partial_path(&out);
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let mut holding = false;
        if partial.is_file() {
            // Complete chunks only: the recorder writes one per 1 MiB of messages.
            let _ = hopbench_recording::reader::read_recording(&partial, |item| {
                if let RecordItem::Telemetry(t) = item {
                    holding |= t.phase == Phase::Hold;
                }
            });
        }
        if holding {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "no sample of the hold reached {}",
            partial.display()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let killed = std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(130), "{}\n{}", stdout(&o), stderr(&o));
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["result"]["outcome"], "aborted");
    assert!(v["result"]["reason"]
        .as_str()
        .unwrap()
        .contains("interrupted"));
    let rec = read_recording(&out);
    let samples = rec.of("/telemetry");
    assert!(samples.len() > 500, "{} samples", samples.len());
    let last = samples.last().unwrap();
    assert_eq!(
        last["phase"], "idle",
        "the motor was stopped before the end"
    );
    assert_eq!(rec.of("/experiment")[1]["outcome"], "aborted");
}

#[test]
fn the_same_seed_over_a_pty_records_the_same_samples_bit_for_bit() {
    let run = |name: &str| {
        let mock = Mock::start(&["--seed", "21"]);
        let out = scratch_dir(name).join("r.mcap");
        // 120 rad/s under-tracks by more than the 3 % settle tolerance: it never
        // settles, so the brake starts at the settle deadline, a host-side decision.
        let o = brake(
            &mock.path,
            &out,
            &["--omega", "120", "--brake-time", "0.3", "--hold", "0.5"],
        );
        assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
        let rec = read_recording(&out);
        let samples: Vec<Value> = rec.of("/telemetry").into_iter().cloned().collect();
        let events: Vec<Value> = rec.of("/events").into_iter().cloned().collect();
        (samples, events)
    };
    let (a, ea) = run("recording-seed-a");
    let (b, eb) = run("recording-seed-b");
    assert!(a.len() > 1000);
    assert_eq!(ea, eb);
    assert!(a == b, "{} and {} samples", a.len(), b.len());
}

/// Protocol version 2 and its schema fingerprint, as the hosts of that release framed
/// their messages (`protocol/src/frame.rs` and `fingerprint.rs` before protocol 3).
const OLD_PROTOCOL_VERSION: u8 = 2;
const OLD_SCHEMA_FINGERPRINT: u32 = 0x7460_414e;

/// `message` framed as a host of protocol 2 frames it: version byte 2, postcard of
/// `(seq, message)`, CRC-32/ISO-HDLC over its fingerprint and the body, COBS, 0x00.
fn old_host_frame(seq: u32, message: &hopbench_protocol::HostMessage) -> Vec<u8> {
    let mut body = vec![OLD_PROTOCOL_VERSION];
    let mut buf = [0u8; 64];
    body.extend_from_slice(postcard::to_slice(&(seq, message), &mut buf).unwrap());
    let crc = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);
    let mut digest = crc.digest();
    digest.update(&OLD_SCHEMA_FINGERPRINT.to_le_bytes());
    digest.update(&body);
    body.extend_from_slice(&digest.finalize().to_le_bytes());
    let mut framed = vec![0u8; cobs::max_encoding_length(body.len())];
    let n = cobs::encode(&body, &mut framed);
    framed.truncate(n);
    framed.push(0);
    framed
}

/// The PTY opened as a serial port is (raw: no echo, no line editing).
fn open_raw(path: &str) -> std::fs::File {
    use std::os::fd::AsRawFd;
    let port = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(path)
        .expect("open the PTY");
    // SAFETY: termios calls on the descriptor of the file just opened.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        assert_eq!(libc::tcgetattr(port.as_raw_fd(), &mut t), 0);
        libc::cfmakeraw(&mut t);
        t.c_cc[libc::VMIN] = 0;
        t.c_cc[libc::VTIME] = 1;
        assert_eq!(libc::tcsetattr(port.as_raw_fd(), libc::TCSANOW, &t), 0);
    }
    port
}

#[test]
fn a_host_of_protocol_2_meeting_the_board_sees_only_frames_of_version_3() {
    use std::io::{Read, Write};
    let mock = Mock::start(&[]);
    let mut port = open_raw(&mock.path);
    let hello = hopbench_protocol::HostMessage::Hello {
        protocol_version: u16::from(OLD_PROTOCOL_VERSION),
    };
    port.write_all(&old_host_frame(1, &hello)).unwrap();
    // Read what the board sends back (its idle telemetry, and whatever it answers).
    let mut bytes = Vec::new();
    let mut frames: Vec<Vec<u8>> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(20);
    while frames.len() < 16 {
        assert!(
            Instant::now() < deadline,
            "the board sent {} frames",
            frames.len()
        );
        let mut buf = [0u8; 4096];
        let n = port.read(&mut buf).unwrap_or(0);
        bytes.extend_from_slice(&buf[..n]);
        while let Some(end) = bytes.iter().position(|&b| b == 0) {
            let frame: Vec<u8> = bytes.drain(..=end).collect();
            if frame.len() > 1 {
                frames.push(frame[..frame.len() - 1].to_vec());
            }
        }
    }
    for framed in &frames {
        let mut raw = vec![0u8; framed.len()];
        let n = cobs::decode(framed, &mut raw).expect("COBS").frame_size();
        let raw = &raw[..n];
        // What the old host's decoder reads first: the version byte, 3 and not its 2.
        // That host's handshake turns such frames into its version-mismatch refusal
        // (`SessionError::VersionMismatch`, both versions named).
        assert_eq!(raw[0], hopbench_protocol::PROTOCOL_VERSION);
        assert_ne!(raw[0], OLD_PROTOCOL_VERSION);
        let (_, m): (u32, hopbench_protocol::DeviceMessage) =
            hopbench_protocol::decode_raw(raw).expect("a frame of the board's version");
        assert!(
            !matches!(m, hopbench_protocol::DeviceMessage::HelloAck(_)),
            "the board answered an old host's Hello: {m:?}"
        );
    }
    drop(port);
    // The board counted the old host's frame as one of another version, and a host of
    // this version is still served by it.
    let dir = scratch_dir("recording-old-host");
    let out = dir.join("after.mcap");
    let o = brake(&mock.path, &out, &["--omega", "200", "--brake-time", "0.2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    let device = &v["result"]["device_link"];
    assert!(device["wrong_version"].as_u64().unwrap() >= 1, "{v}");
}
