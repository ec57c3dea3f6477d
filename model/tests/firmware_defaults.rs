//! The firmware's compiled-in default gains must be what the host designs for the
//! paper's motor at Ts = 0.5 ms (2 % settling 0.1 s, no overshoot): the board cannot
//! run the design itself, so this test keeps the two from drifting apart.
use hopbench_firmware::params::{DEFAULT_G, DEFAULT_K1, DEFAULT_K2, DEFAULT_SAMPLE_TIME_US};
use hopbench_model::design::{design, Plant, PoleSpec, SimSpec};
use hopbench_model::motor::MotorModel;
use hopbench_model::params::Params;

#[test]
fn firmware_default_gains_match_the_host_design() {
    let params = Params::default_paper();
    let ts = f64::from(DEFAULT_SAMPLE_TIME_US) * 1e-6;
    let motor = MotorModel::new(params.motor);
    let d = motor.discretize(ts).expect("paper motor discretizes");
    let plant = Plant {
        phi: d.phi,
        gamma: d.gamma,
        ts,
        continuous: Some(motor.continuous()),
    };
    let poles = PoleSpec::Response {
        settling_s: 0.1,
        overshoot_pct: 0.0,
    };
    let sim = SimSpec {
        step_rad_s: 100.0,
        supply_v: 24.0,
        duration_s: 0.5,
    };
    let host = design(&plant, &poles, &sim).expect("design succeeds");
    let close = |fw: f32, host: f64, what: &str| {
        let rel = (f64::from(fw) - host).abs() / host.abs();
        assert!(
            rel < 1e-4,
            "{what}: firmware {fw} vs host design {host} (rel {rel:e})"
        );
    };
    close(DEFAULT_K1, host.k[0], "K1");
    close(DEFAULT_K2, host.k[1], "K2");
    close(DEFAULT_G, host.g, "G");
}

#[test]
fn every_speed_the_planner_accepts_is_a_target_the_device_accepts() {
    let params = Params::default_paper();
    let device = hopbench_firmware::DeviceParams::mkr1000_default();
    let highest_target =
        device.limits.max_speed_rad_s * hopbench_firmware::profile::TARGET_TRIP_MARGIN;
    let reach = params.max_motor_speed_rad_s();
    assert!(
        reach < f64::from(highest_target),
        "planner allows omega_f up to {reach} rad/s, the device only {highest_target} rad/s"
    );
}
