//! `protocol/PROTOCOL.md` against the code: every number a client takes from it (the
//! header's constants, the limits and timings of section 9, the golden frames, the
//! Nack reasons) is the one the firmware, the mock and the host use.
use std::collections::BTreeMap;

use hopbench_bench::link::session::SessionOptions;
use hopbench_firmware::link::{REFUSED_SPAN_MAX, REPLIES_WAITING_MAX};
use hopbench_firmware::params::{
    DeviceParams, DEFAULT_SAMPLE_TIME_US, MKR1000_SENSOR_RANGE_A, MKR1000_SUPPLY_V,
    MOTOR_BACK_EMF_V_PER_RAD_S,
};
use hopbench_firmware::profile::{MAX_EFFORT_MIN_SPEED_RAD_S, TARGET_TRIP_MARGIN};
use hopbench_protocol::frame::{encode_frame_vec, MAX_RAW_LEN};
use hopbench_protocol::sync::CHECKPOINT_MIN_TICKS;
use hopbench_protocol::{
    Brake, DeviceMessage, HostMessage, NackReason, MAX_FRAME_LEN, PROTOCOL_VERSION,
    SCHEMA_FINGERPRINT, TELEMETRY_BATCH_MAX, VERSION_STR_MAX,
};
use hopbench_sim::device::{BOARD_TX_BUFFER, SYNC_TIMEOUT};
use hopbench_sim::MockOptions;

fn doc() -> String {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../protocol/PROTOCOL.md");
    std::fs::read_to_string(path).expect("protocol/PROTOCOL.md")
}

/// The rows `| <name> | `<value>` | ...` of the doc's tables: name (backticks kept)
/// to value (backticks stripped).
fn table_rows(doc: &str) -> BTreeMap<String, String> {
    doc.lines()
        .filter_map(|l| {
            let cells: Vec<&str> = l.split('|').map(str::trim).collect();
            let (name, value) = (cells.get(1)?, cells.get(2)?);
            let value = value.strip_prefix('`')?.strip_suffix('`')?;
            Some((name.to_string(), value.to_string()))
        })
        .collect()
}

fn ms(d: std::time::Duration) -> String {
    format!("{} ms", d.as_millis())
}

#[test]
fn the_constants_in_the_protocol_document_are_the_code_s() {
    let doc = doc();
    let rows = table_rows(&doc);
    let defaults = DeviceParams::mkr1000_default().default_config;
    let session = SessionOptions::default();
    let want: Vec<(&str, String)> = vec![
        ("`PROTOCOL_VERSION`", PROTOCOL_VERSION.to_string()),
        (
            "`SCHEMA_FINGERPRINT`",
            format!("{SCHEMA_FINGERPRINT:#010x}"),
        ),
        ("`MAX_FRAME_LEN`", MAX_FRAME_LEN.to_string()),
        ("`MAX_RAW_LEN`", MAX_RAW_LEN.to_string()),
        ("`TELEMETRY_BATCH_MAX`", TELEMETRY_BATCH_MAX.to_string()),
        ("`VERSION_STR_MAX`", VERSION_STR_MAX.to_string()),
        ("`REPLIES_WAITING_MAX`", REPLIES_WAITING_MAX.to_string()),
        ("`REFUSED_SPAN_MAX`", REFUSED_SPAN_MAX.to_string()),
        ("`TARGET_TRIP_MARGIN`", TARGET_TRIP_MARGIN.to_string()),
        (
            "`MAX_EFFORT_MIN_SPEED_RAD_S`",
            MAX_EFFORT_MIN_SPEED_RAD_S.to_string(),
        ),
        ("`MKR1000_SUPPLY_V`", MKR1000_SUPPLY_V.to_string()),
        (
            "`MKR1000_SENSOR_RANGE_A`",
            MKR1000_SENSOR_RANGE_A.to_string(),
        ),
        (
            "`DEFAULT_SAMPLE_TIME_US`",
            DEFAULT_SAMPLE_TIME_US.to_string(),
        ),
        (
            "default `watchdog_timeout_ms`",
            defaults.watchdog_timeout_ms.to_string(),
        ),
        (
            "default `telemetry_decimation`",
            defaults.telemetry_decimation.to_string(),
        ),
        ("`CHECKPOINT_MIN_TICKS`", CHECKPOINT_MIN_TICKS.to_string()),
        ("`SYNC_TIMEOUT`", ms(SYNC_TIMEOUT)),
        (
            "`max_lead_us`",
            MockOptions::default().max_lead_us.to_string(),
        ),
        ("host heartbeat, device time", ms(session.heartbeat_device)),
        ("host heartbeat, wall time", ms(session.heartbeat_wall)),
    ];
    for (name, value) in &want {
        assert_eq!(
            rows.get(*name).map(String::as_str),
            Some(value.as_str()),
            "PROTOCOL.md's row {name}"
        );
    }
    // The prose quotes the same numbers.
    let v = PROTOCOL_VERSION;
    let le: Vec<String> = SCHEMA_FINGERPRINT
        .to_le_bytes()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    for text in [
        format!("# hopbench wire protocol, version {v}"),
        format!("`version` = `{v:#04x}`"),
        format!("`Hello {{ protocol_version: {v} }}`"),
        format!("`protocol_version == {v}`"),
        format!("`schema_fingerprint == {SCHEMA_FINGERPRINT:#010x}`"),
        format!("hopbench v{v}\n"),
        format!("(`{}`)", le.join(" ")),
        format!("**Version {v}**"),
        format!("At most `REPLIES_WAITING_MAX` ({REPLIES_WAITING_MAX})"),
        format!("`TARGET_TRIP_MARGIN` ({TARGET_TRIP_MARGIN})"),
        format!("({MKR1000_SUPPLY_V} V on the bench,\n  `MKR1000_SUPPLY_V`)"),
        format!("({MKR1000_SENSOR_RANGE_A} A, the current\n  sensor's range"),
        format!(
            "{MKR1000_SUPPLY_V} V /\n  {MOTOR_BACK_EMF_V_PER_RAD_S} V/(rad/s) = {:.1} rad/s on the bench",
            DeviceParams::mkr1000_default().limits.max_speed_rad_s
        ),
        format!(
            "tick, {} samples a second",
            1_000_000 / DEFAULT_SAMPLE_TIME_US
        ),
        format!("USB transmit buffer ({BOARD_TX_BUFFER} bytes)"),
    ] {
        assert!(doc.contains(&text), "PROTOCOL.md lacks {text:?}");
    }
}

#[test]
fn the_golden_frames_in_the_protocol_document_are_what_the_code_sends() {
    let doc = doc();
    let hex = |bytes: Vec<u8>| {
        bytes
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let hello = HostMessage::Hello {
        protocol_version: PROTOCOL_VERSION as u16,
    };
    let nack = DeviceMessage::Nack {
        seq: 1234,
        reason: NackReason::NotConfigured,
    };
    let brake = HostMessage::Brake(Brake::Ramp {
        duration_us: 250_000,
    });
    for frame in [
        encode_frame_vec(0, &hello).unwrap(),
        encode_frame_vec(1234, &HostMessage::Heartbeat).unwrap(),
        encode_frame_vec(300, &nack).unwrap(),
        encode_frame_vec(u32::MAX, &brake).unwrap(),
    ] {
        let h = hex(frame);
        assert!(doc.contains(&format!("`{h}`")), "PROTOCOL.md lacks {h}");
    }
}

#[test]
fn every_nack_reason_is_documented_with_its_index() {
    let doc = doc();
    for r in NackReason::ALL {
        let text = format!("{} `{r:?}`", r as u8);
        assert!(doc.contains(&text), "PROTOCOL.md lacks {text:?}");
    }
}
