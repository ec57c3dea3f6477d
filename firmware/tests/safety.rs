//! Safety trips latch Fault with the outputs off; the watchdog stops a silent run.
mod common;

use common::*;
use hopbench_protocol::{DeviceMessage, EventKind, FaultCode, HostMessage, Phase};

fn spinning(target: f32) -> Bench {
    let mut b = Bench::new();
    let c = b.default_config();
    b.configure(c);
    b.send(spin(target, 2000.0));
    b.run_until(Phase::Hold, 2000);
    b
}

fn assert_tripped(b: &mut Bench, code: FaultCode) {
    assert_eq!(b.fw.phase(), Phase::Fault);
    assert_ne!(b.fw.latched_faults() & code.bit(), 0);
    assert!(b
        .events()
        .iter()
        .any(|e| matches!(e, EventKind::Fault { code: c, .. } if *c == code)));
    b.tick();
    assert!(!b.plant.enabled && b.plant.volts == 0.0, "outputs off");
    // Latched: commands other than ClearFault are refused.
    let r = b.send(spin(10.0, 10.0));
    assert!(matches!(
        r,
        DeviceMessage::Nack {
            reason: hopbench_protocol::NackReason::Faulted,
            ..
        }
    ));
}

#[test]
fn overspeed_trips() {
    let mut b = spinning(100.0);
    // A second configuration would need Idle; push the flywheel instead.
    let max = b.default_config().max_speed_rad_s as f64;
    b.plant.omega = max + 20.0;
    b.ticks(20);
    assert_tripped(&mut b, FaultCode::Overspeed);
}

#[test]
fn overcurrent_trips() {
    let mut b = spinning(100.0);
    b.plant.current_override = Some(b.default_config().max_current_a + 0.5);
    b.tick();
    assert_tripped(&mut b, FaultCode::Overcurrent);
}

#[test]
fn sensor_nan_and_encoder_jump_trip() {
    let mut b = spinning(100.0);
    b.plant.current_override = Some(f32::NAN);
    b.tick();
    assert_tripped(&mut b, FaultCode::Sensor);
    let mut b = spinning(100.0);
    b.plant.count_offset = 1_000_000;
    b.tick();
    assert_tripped(&mut b, FaultCode::Sensor);
}

#[test]
fn stall_trips_after_its_window_only() {
    let mut b = Bench::new();
    let c = b.default_config();
    b.configure(c);
    b.plant.locked = true;
    b.send(spin(300.0, 1e9));
    b.ticks(100);
    assert_ne!(b.fw.phase(), Phase::Fault, "not before the window");
    b.ticks(1000);
    assert_tripped(&mut b, FaultCode::Stall);
}

#[test]
fn supply_overload_trips_when_sustained() {
    let mut b = spinning(100.0);
    let limit = b.fw.params().limits.supply_current_a;
    b.plant.current_override = Some(limit + 0.5);
    b.ticks(50);
    assert_eq!(b.fw.phase(), Phase::Hold, "short peaks pass");
    b.ticks(600);
    assert_tripped(&mut b, FaultCode::Supply);
}

#[test]
fn emergency_stop_latches_and_clear_fault_needs_rest() {
    let mut b = spinning(150.0);
    assert!(matches!(
        b.send(HostMessage::EmergencyStop),
        DeviceMessage::Ack { .. }
    ));
    assert_tripped(&mut b, FaultCode::EmergencyStop);
    let r = b.send(HostMessage::ClearFault);
    assert!(
        matches!(r, DeviceMessage::Nack { .. }),
        "still spinning: {r:?}"
    );
    b.plant.omega = 0.0;
    b.ticks(40);
    assert!(matches!(
        b.send(HostMessage::ClearFault),
        DeviceMessage::Ack { .. }
    ));
    assert_eq!(b.fw.phase(), Phase::Idle);
    assert_eq!(b.fw.latched_faults(), 0);
    assert!(b.events().contains(&EventKind::FaultCleared));
    assert_eq!(
        b.phase_changes()[b.phase_changes().len() - 2..],
        [(Phase::Hold, Phase::Fault), (Phase::Fault, Phase::Idle)]
    );
}

#[test]
fn watchdog_stops_a_silent_run_and_heartbeats_keep_it_fed() {
    let mut b = Bench::new();
    let c = hopbench_protocol::Config {
        watchdog_timeout_ms: 50,
        ..b.default_config()
    };
    b.configure(c);
    b.send(spin(120.0, 2000.0));
    // Heartbeats every 40 ms keep it running for a second.
    for _ in 0..25 {
        b.ticks(80);
        assert!(matches!(
            b.send(HostMessage::Heartbeat),
            DeviceMessage::Ack { .. }
        ));
    }
    assert_eq!(b.fw.phase(), Phase::Hold);
    assert!(!b.events().contains(&EventKind::WatchdogExpired));
    // Silence: exactly 100 ticks later it stops, then returns to Idle.
    b.ticks(99);
    assert_eq!(b.fw.phase(), Phase::Hold);
    b.tick();
    assert_eq!(b.fw.phase(), Phase::Stopping);
    assert!(b.events().contains(&EventKind::WatchdogExpired));
    b.run_until(Phase::Idle, 4000);
    assert!(b.plant.min_omega > -0.5);
    let changes = b.phase_changes();
    assert_eq!(
        changes[changes.len() - 2..],
        [
            (Phase::Hold, Phase::Stopping),
            (Phase::Stopping, Phase::Idle)
        ]
    );
}
