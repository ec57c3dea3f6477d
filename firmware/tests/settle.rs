//! What "settled" means: the speed within the settle tolerance of the target for the
//! whole hold time, without a break; an excursion restarts the count.
use hopbench_firmware::profile::{Events, Profile};
use hopbench_protocol::{EventKind, Phase, SpinUp};

const TS: f32 = 0.0005;

/// A profile in Hold at 100 rad/s (tolerance 2 rad/s, hold 10 ms = 20 ticks).
fn holding() -> Profile {
    let mut p = Profile::default();
    let mut ev = Events::new();
    let s = SpinUp {
        target_rad_s: 100.0,
        ramp_rad_s2: 1.0e6,
        settle_tolerance_rad_s: 2.0,
        hold_ms: 10,
    };
    p.start_spin_up(&s, 100.0, TS, &mut ev);
    p.advance(100.0, 100.0, false, &mut ev);
    assert_eq!(p.phase(), Phase::Hold);
    p
}

/// Feeds `speeds` in Hold; the ticks (from 0) at which Settled was reported.
fn settled_at(p: &mut Profile, speeds: impl IntoIterator<Item = f32>) -> Vec<usize> {
    let mut at = Vec::new();
    for (k, v) in speeds.into_iter().enumerate() {
        let mut ev = Events::new();
        p.advance(v, v, false, &mut ev);
        if ev.iter().any(|e| matches!(e, EventKind::Settled { .. })) {
            at.push(k);
        }
    }
    at
}

#[test]
fn settled_once_the_speed_stayed_in_tolerance_for_the_hold_time() {
    let mut p = holding();
    // In tolerance from the first Hold tick: 20 ticks of hold, reported on the 21st.
    let at = settled_at(&mut p, std::iter::repeat_n(98.5, 40));
    assert_eq!(at, [20]);
    assert!(p.settled());
}

#[test]
fn an_excursion_restarts_the_hold() {
    let mut p = holding();
    // 15 ticks in, one tick 2.5 rad/s short, then in again: the hold starts over.
    let speeds = std::iter::repeat_n(99.0, 15)
        .chain(std::iter::once(97.5))
        .chain(std::iter::repeat_n(101.9, 40));
    assert_eq!(settled_at(&mut p, speeds), [16 + 20]);
}

#[test]
fn a_speed_held_outside_the_tolerance_never_settles() {
    let mut p = holding();
    // The steady deficit of a loop without integral action, just outside the band.
    assert!(settled_at(&mut p, std::iter::repeat_n(97.9, 400)).is_empty());
    assert!(!p.settled());
}
