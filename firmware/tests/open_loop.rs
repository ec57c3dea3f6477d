//! The open-loop pulse and the reverse-motion trip: the pulse's limits and refusals,
//! its end by itself, by a Stop and by the watchdog, the safety checks watching it,
//! and the trip that turns a reversed encoder or motor into a latched fault instead
//! of a runaway.
//!
//! The trip's window is the safety module's documented one, written out here in ticks
//! of the default 0.5 ms period (not read from the firmware), so that a window changed
//! there fails here.
mod common;

use common::*;
use hopbench_protocol::{
    Config, DeviceMessage, EventKind, FaultCode, HostMessage, NackReason, OpenLoop, Phase,
    OPEN_LOOP_MAX_MS, OPEN_LOOP_MAX_V,
};

/// 0.05 s of a forward voltage on a wheel turning backwards, in ticks of 0.5 ms.
const REVERSE_TICKS: usize = 100;
/// The forward voltage the reverse-motion check needs to exceed, V.
const REVERSE_VOLTS: f32 = 1.0;

fn pulse(voltage_v: f32, duration_ms: u32) -> HostMessage {
    HostMessage::OpenLoop(OpenLoop {
        voltage_v,
        duration_ms,
    })
}

fn nack_of(reply: DeviceMessage) -> Option<NackReason> {
    match reply {
        DeviceMessage::Nack { reason, .. } => Some(reason),
        _ => None,
    }
}

#[test]
fn a_pulse_outside_its_limits_or_out_of_turn_is_refused_with_the_reason() {
    let mut rig = Rig::new();
    assert_eq!(
        nack_of(rig.send(pulse(2.0, 100))),
        Some(NackReason::NotConfigured)
    );
    let config = rig.quiet_config();
    rig.accept(HostMessage::Configure(config));
    let above = f32::from_bits(OPEN_LOOP_MAX_V.to_bits() + 1);
    for (msg, want) in [
        (pulse(0.0, 100), NackReason::BadParameter),
        (pulse(-1.0, 100), NackReason::BadParameter),
        (pulse(f32::NAN, 100), NackReason::BadParameter),
        (pulse(f32::INFINITY, 100), NackReason::BadParameter),
        (pulse(2.0, 0), NackReason::BadParameter),
        (pulse(above, 100), NackReason::OutOfLimits),
        (pulse(2.0, OPEN_LOOP_MAX_MS + 1), NackReason::OutOfLimits),
    ] {
        assert_eq!(nack_of(rig.send(msg.clone())), Some(want), "{msg:?}");
        assert_eq!(rig.fw.phase(), Phase::Idle, "{msg:?} changed nothing");
    }
    // Below the configured maximum voltage too.
    let low = Config {
        max_voltage_v: 1.5,
        ..config
    };
    rig.accept(HostMessage::Configure(low));
    assert_eq!(
        nack_of(rig.send(pulse(2.0, 100))),
        Some(NackReason::OutOfLimits)
    );
    rig.accept(HostMessage::Configure(config));
    // At the limits: accepted.
    rig.accept(pulse(OPEN_LOOP_MAX_V, OPEN_LOOP_MAX_MS));
    assert_eq!(rig.fw.phase(), Phase::OpenLoop);
    // Not while a pulse runs, nor in a faulted device.
    assert_eq!(
        nack_of(rig.send(pulse(1.0, 10))),
        Some(NackReason::InvalidInState)
    );
    rig.accept(HostMessage::EmergencyStop);
    assert_eq!(nack_of(rig.send(pulse(1.0, 10))), Some(NackReason::Faulted));
}

#[test]
fn the_pulse_applies_its_voltage_for_its_duration_then_turns_the_outputs_off() {
    let mut rig = Rig::new();
    let config = rig.quiet_config();
    rig.accept(HostMessage::Configure(config));
    rig.accept(pulse(2.5, 10));
    // 10 ms are 20 ticks of 0.5 ms.
    for k in 0..20 {
        rig.tick();
        assert_eq!(
            rig.bridge,
            Bridge {
                enabled: true,
                volts: 2.5
            },
            "tick {k}"
        );
        assert_eq!(rig.fw.phase(), Phase::OpenLoop, "tick {k}");
    }
    rig.tick();
    assert_eq!(rig.fw.phase(), Phase::Idle);
    assert!(!rig.bridge.enabled, "outputs off after the pulse");
    let changes: Vec<_> = rig
        .events()
        .into_iter()
        .filter_map(|k| match k {
            EventKind::PhaseChange { from, to } => Some((from, to)),
            _ => None,
        })
        .collect();
    assert_eq!(
        changes,
        vec![
            (Phase::Idle, Phase::OpenLoop),
            (Phase::OpenLoop, Phase::Idle)
        ]
    );
}

#[test]
fn a_stop_or_a_silent_host_ends_the_pulse_early() {
    let mut rig = Rig::new();
    let config = rig.quiet_config();
    rig.accept(HostMessage::Configure(config));
    rig.accept(pulse(2.0, 500));
    rig.ticks(5);
    rig.accept(HostMessage::Stop);
    assert_eq!(rig.fw.phase(), Phase::Idle);
    rig.tick();
    assert!(!rig.bridge.enabled);

    // A 5 ms watchdog (10 ticks) ends a 500 ms pulse.
    let mut rig = Rig::new();
    let config = Config {
        watchdog_timeout_ms: 5,
        ..rig.quiet_config()
    };
    rig.accept(HostMessage::Configure(config));
    rig.accept(pulse(2.0, 500));
    rig.ticks(9);
    assert_eq!(rig.fw.phase(), Phase::OpenLoop);
    rig.tick();
    assert_eq!(rig.fw.phase(), Phase::Idle);
    assert!(rig.events().contains(&EventKind::WatchdogExpired));
    assert!(!rig.bridge.enabled);
}

#[test]
fn the_safety_checks_watch_the_pulse() {
    let mut rig = Rig::new();
    let config = rig.quiet_config();
    rig.accept(HostMessage::Configure(config));
    rig.accept(pulse(2.0, 500));
    rig.ticks(3);
    rig.current = config.max_current_a * 1.01;
    rig.tick();
    assert_eq!(rig.fw.phase(), Phase::Fault);
    assert_eq!(rig.faults()[0].0, FaultCode::Overcurrent);
    assert!(!rig.bridge.enabled);
}

/// A rig whose wheel turns backwards at eight counts per tick (-98 rad/s), its
/// estimate settled, in Idle.
fn turning_backwards() -> Rig {
    let mut rig = Rig::new();
    let config = rig.quiet_config();
    rig.accept(HostMessage::Configure(config));
    rig.counts_per_window = -8 * 16;
    rig.ticks(40);
    rig
}

#[test]
fn a_wheel_turning_against_the_forward_voltage_trips_after_the_window() {
    let mut rig = turning_backwards();
    rig.accept(pulse(2.0, 1000));
    // The first tick applies the pulse; from the next one the check counts.
    rig.tick();
    for k in 0..REVERSE_TICKS - 1 {
        rig.tick();
        assert_eq!(rig.fw.phase(), Phase::OpenLoop, "{k} ticks into the window");
    }
    rig.tick();
    assert_eq!(rig.fw.phase(), Phase::Fault);
    assert_eq!(rig.fw.latched_faults(), FaultCode::ReverseMotion.bit());
    let faults = rig.faults();
    assert_eq!(faults.len(), 1, "{faults:?}");
    assert_eq!(faults[0].0, FaultCode::ReverseMotion);
    assert!(faults[0].1 < -90.0, "the backwards speed: {}", faults[0].1);
    assert_eq!(
        rig.bridge,
        Bridge {
            enabled: false,
            volts: 0.0
        }
    );
    assert_eq!(FaultCode::ReverseMotion.name(), "reverse_motion");
}

#[test]
fn a_voltage_at_the_threshold_or_a_wheel_turning_forward_does_not_trip() {
    // Exactly the threshold voltage, backwards, for the whole 1 s pulse.
    let mut rig = turning_backwards();
    rig.accept(pulse(REVERSE_VOLTS, 1000));
    rig.ticks(2000);
    assert_eq!(rig.fw.latched_faults(), 0, "{:?}", rig.faults());
    // A braking inversion on a wheel turning forward is no reverse motion.
    let mut rig = Rig::new();
    let config = rig.quiet_config();
    rig.counts_per_window = 8 * 16;
    rig.ticks(40);
    rig.enter(Moving::BrakeMaxEffort, config);
    rig.ticks(10 * REVERSE_TICKS);
    assert_eq!(rig.fw.phase(), Phase::Brake, "{:?}", rig.faults());
    assert!(rig.bridge.volts < -REVERSE_VOLTS);
}

/// The simulated motor with its encoder's channels swapped: closed loop sees the
/// wheel turn backwards as it speeds up, and answers with more voltage. The trip
/// stops it within the window, well below the spin-up's target.
#[test]
fn a_reversed_encoder_in_closed_loop_trips_instead_of_running_away() {
    let mut bench = Bench::new();
    let config = Config {
        watchdog_timeout_ms: 600_000,
        ..bench.default_config()
    };
    bench.configure(config);
    let reply = bench.send(spin(300.0, 1000.0));
    assert!(matches!(reply, DeviceMessage::Ack { .. }), "{reply:?}");
    let mut fastest = 0.0f64;
    for _ in 0..4000 {
        let Bench {
            fw, plant, wire, ..
        } = &mut bench;
        let mut enc = EncoderView(hopbench_firmware::Encoder::count(plant).wrapping_neg());
        let mut cur = CurrentView(hopbench_firmware::CurrentSensor::current_a(plant));
        fw.tick(plant, &mut enc, &mut cur, wire);
        plant.advance();
        wire.drain();
        fastest = fastest.max(plant.omega.abs());
        if fw.phase() == Phase::Fault {
            break;
        }
    }
    assert_eq!(bench.fw.phase(), Phase::Fault);
    assert_eq!(bench.fw.latched_faults(), FaultCode::ReverseMotion.bit());
    assert!(
        fastest < 200.0,
        "the wheel reached {fastest} rad/s before the trip"
    );
}
