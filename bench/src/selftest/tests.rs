//! The checks' verdicts on constructed measurements.
use super::*;

fn pulse(first_current_a: f64, peak_speed_rad_s: f64) -> PulseView {
    PulseView {
        samples: 600,
        first_current_a,
        peak_speed_rad_s,
        last_speed_rad_s: peak_speed_rad_s,
        last_current_a: first_current_a / 2.0,
        last_voltage_v: f64::from(PULSE_V),
    }
}

#[test]
fn the_signs_of_current_and_speed_name_the_reversed_part() {
    let cases = [
        (0.2, 30.0, Status::Pass, Status::Pass, None),
        (
            0.2,
            -30.0,
            Status::Pass,
            Status::Fail,
            Some("encoder channels"),
        ),
        (
            -0.2,
            30.0,
            Status::Fail,
            Status::Pass,
            Some("current sensor reversed"),
        ),
        (
            -0.2,
            -30.0,
            Status::Fail,
            Status::Fail,
            Some("motor leads swapped"),
        ),
    ];
    for (i, w, want_sign, want_dir, cause) in cases {
        let (sign, dir) = check_signs(&pulse(i, w), &[], true);
        assert_eq!(
            (sign.status, dir.status),
            (want_sign, want_dir),
            "{i} A, {w} rad/s"
        );
        if let Some(cause) = cause {
            let named = [&sign, &dir]
                .iter()
                .filter_map(|c| c.cause.as_deref())
                .any(|c| c.contains(cause));
            assert!(named, "{cause}: {sign:?} {dir:?}");
        }
    }
    // No current, no motion: the motor or the bridge.
    let (sign, dir) = check_signs(&pulse(0.001, 0.0), &[], true);
    assert!(sign.cause.unwrap().contains("not connected"));
    assert_eq!(dir.status, Status::Skipped);
    // Current but no motion: the encoder or a blocked wheel.
    let (_, dir) = check_signs(&pulse(0.2, 0.5), &[], true);
    assert!(dir.cause.unwrap().contains("encoder"));
    // Another trip during the pulse fails both with its name.
    let (sign, _) = check_signs(&pulse(0.2, 30.0), &[(FaultCode::Overcurrent, 9.0)], true);
    assert!(sign.cause.unwrap().contains("overcurrent"));
    // The reverse-motion trip is noted, the cause still the wiring's.
    let (_, dir) = check_signs(
        &pulse(0.2, -12.0),
        &[(FaultCode::ReverseMotion, -12.0)],
        true,
    );
    assert!(dir.detail.contains("reverse-motion trip"), "{}", dir.detail);
    assert!(dir.cause.unwrap().contains("encoder channels"));
    // A pulse that never ended is the firmware's fault.
    let (sign, _) = check_signs(&pulse(0.2, 30.0), &[], false);
    assert!(sign.detail.contains("did not end"));
}

#[test]
fn the_counts_per_revolution_follow_the_back_emf_speed() {
    let motor = Params::default_paper().motor;
    // u - R i = K w: a view whose measured speed is the back-emf one passes.
    let (u, i) = (3.0, 0.1);
    let emf = (u - motor.resistance_ohm * i) / motor.emf_constant_v_s_rad;
    let view = |measured: f64| PulseView {
        samples: 600,
        first_current_a: 0.25,
        peak_speed_rad_s: measured,
        last_speed_rad_s: measured,
        last_current_a: i,
        last_voltage_v: u,
    };
    assert_eq!(
        check_counts_per_rev(&view(emf), &motor, 1024).status,
        Status::Pass
    );
    assert_eq!(
        check_counts_per_rev(&view(emf / 1.2), &motor, 1024).status,
        Status::Pass,
        "a K 20 % off is the identification's to name"
    );
    // A figure twice the encoder's halves every speed.
    let c = check_counts_per_rev(&view(emf / 2.0), &motor, 2048);
    assert_eq!(c.status, Status::Fail);
    assert!(
        c.cause
            .unwrap()
            .contains("about 1024 per revolution, not the 2048"),
        "{:?}",
        c.detail
    );
    assert!(c.fix.unwrap().contains("encoder_counts_per_rev"));
}

#[test]
fn the_offset_and_the_round_trip_have_their_limits() {
    assert_eq!(check_offset(0.01).status, Status::Pass);
    assert_eq!(check_offset(-OFFSET_LIMIT_A * 1.01).status, Status::Fail);
    assert_eq!(check_round_trip(&mut [0.1, 0.2, 80.0]).status, Status::Pass);
    assert_eq!(
        check_round_trip(&mut [60.0, 70.0, 0.1]).status,
        Status::Fail
    );
}

fn event(time_us: u64, kind: EventKind) -> Event {
    Event {
        time_us,
        index: 0,
        kind,
    }
}

#[test]
fn the_watchdog_must_expire_on_time_and_stop() {
    let ts = 5e-4;
    let spin = event(
        1_000,
        EventKind::PhaseChange {
            from: Phase::Idle,
            to: Phase::SpinUp,
        },
    );
    let stop = |t| {
        event(
            t,
            EventKind::PhaseChange {
                from: Phase::Hold,
                to: Phase::Stopping,
            },
        )
    };
    let on_time = 1_000 + u64::from(SELFTEST_WATCHDOG_MS) * 1000;
    let ok = [
        spin,
        event(on_time, EventKind::WatchdogExpired),
        stop(on_time),
    ];
    assert_eq!(check_watchdog(&ok, ts).status, Status::Pass);
    let late = on_time + (WATCHDOG_SLACK_MS + 1) * 1000;
    let slow = [spin, event(late, EventKind::WatchdogExpired), stop(late)];
    assert_eq!(check_watchdog(&slow, ts).status, Status::Fail);
    let early = [
        spin,
        event(on_time - 2000, EventKind::WatchdogExpired),
        stop(on_time),
    ];
    assert_eq!(check_watchdog(&early, ts).status, Status::Fail);
    let never = check_watchdog(&[spin], ts);
    assert!(never.detail.contains("no expiry"));
}

fn sample(time_us: u64, speed: f32, phase: Phase) -> Sample {
    Sample {
        time_us,
        speed_rad_s: speed,
        phase,
        ..Sample::default()
    }
}

#[test]
fn the_emergency_stop_must_bring_the_wheel_to_rest_in_time() {
    let stop_us = 10_000;
    let coast = |rest_after_s: f64| {
        let rest_us = stop_us + (rest_after_s * 1e6) as u64;
        vec![
            sample(stop_us - 500, 100.0, Phase::Hold),
            sample(stop_us, 100.0, Phase::Fault),
            sample(rest_us - 500, 1.0, Phase::Fault),
            sample(rest_us, 0.0, Phase::Fault),
        ]
    };
    assert_eq!(check_estop(&coast(0.6)).status, Status::Pass);
    let slow = check_estop(&coast(ESTOP_REST_LIMIT_S + 0.1));
    assert_eq!(slow.status, Status::Fail);
    assert!(slow.cause.unwrap().contains("bridge"));
    let ignored = check_estop(&[sample(0, 100.0, Phase::Hold)]);
    assert!(ignored.detail.contains("did not enter Fault"));
}

#[test]
fn a_failed_handshake_names_the_version_or_the_fingerprint_and_skips_the_rest() {
    let mismatch = |device_version, device_fingerprint| SessionError::VersionMismatch {
        device_version,
        device_fingerprint,
        host_version: 3,
        host_fingerprint: 0x1111_2222,
    };
    let r = handshake_failed(&mismatch(Some(3), Some(0x3333_4444)));
    assert_eq!(r.check("handshake").unwrap().status, Status::Pass);
    let f = r.check("fingerprint").unwrap();
    assert_eq!(f.status, Status::Fail);
    assert!(f.detail.contains("0x33334444"), "{}", f.detail);
    assert_eq!(r.check("direction").unwrap().status, Status::Skipped);
    let r = handshake_failed(&mismatch(Some(2), None));
    let h = r.check("handshake").unwrap();
    assert_eq!(h.status, Status::Fail);
    assert!(h.detail.contains("version 2"), "{}", h.detail);
    // A refused Hello tells only that the host's version was refused.
    let r = handshake_failed(&mismatch(None, None));
    let h = r.check("handshake").unwrap();
    assert_eq!(h.status, Status::Fail);
    assert_eq!(h.detail, "the device refused protocol version 3");
    let r = handshake_failed(&SessionError::LinkSilent(Duration::from_secs(5)));
    assert!(r
        .check("handshake")
        .unwrap()
        .cause
        .as_deref()
        .unwrap()
        .contains("Hello"));
    assert!(!r.passed);
}
