//! Robot, motor and bench parameters, and their TOML file.
//!
//! The default file, `model/robot/default.toml`, holds the paper's tables and is compiled
//! into the binary. `--robot FILE` replaces it. A file with a missing, unknown or
//! non-physical field is refused with the field's name and its line.
use std::ops::Range;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use toml::Spanned;

use crate::mock::{MockParams, MockParamsError};

/// The shipped parameter file: the paper's robot, motor and bench tables.
pub const DEFAULT_TOML: &str = include_str!("../robot/default.toml");

/// Name used in messages for the compiled-in default file.
pub const DEFAULT_SOURCE: &str = "<built-in default robot>";

/// The hopping robot and the body it stands on (hop3..hop13).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RobotParams {
    /// Surface gravity of the asteroid, m/s^2 (g; Itokawa 77e-6).
    pub gravity_m_s2: f64,
    /// Escape speed of the asteroid, m/s; launches at or above it are refused.
    pub escape_speed_m_s: f64,
    /// Half the angle between spikes, degrees (alpha; 45 for a cube).
    pub alpha_deg: f64,
    /// Spike length, m (l).
    pub spike_length_m: f64,
    /// Platform mass, kg (m_p).
    pub platform_mass_kg: f64,
    /// Flywheel mass, kg (m_f).
    pub flywheel_mass_kg: f64,
    /// Platform rotational inertia, kg m^2 (I_p).
    pub platform_inertia_kg_m2: f64,
    /// Flywheel rotational inertia, kg m^2 (I_f).
    pub flywheel_inertia_kg_m2: f64,
}

/// The DC motor with its flywheel (dC10).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MotorParams {
    /// Rotor plus flywheel inertia, kg m^2 (J).
    pub inertia_kg_m2: f64,
    /// Viscous friction, N m s (b).
    pub friction_n_m_s: f64,
    /// Back-emf constant, V s/rad, equal to the torque constant in N m/A (K).
    pub emf_constant_v_s_rad: f64,
    /// Winding inductance, H (L).
    pub inductance_h: f64,
    /// Winding resistance, ohm (R).
    pub resistance_ohm: f64,
}

/// The bench's supply and controller rate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BenchParams {
    /// Supply voltage, V: the motor voltage saturates at +/- this value.
    pub supply_voltage_v: f64,
    /// Supply current limit, A: times K it bounds the braking torque.
    pub supply_current_limit_a: f64,
    /// Control period of the discrete controller, s.
    pub sample_time_s: f64,
    /// Encoder counts per flywheel revolution, x4 quadrature, that the device's speed
    /// estimate is built on (on the board `MKR1000_COUNTS_PER_REV`, which must equal
    /// it). Optional: without it, `[mock] counts_per_rev`; see
    /// [`Params::encoder_counts_per_rev`]. The mock's firmware is given this figure
    /// while its simulated encoder has `[mock] counts_per_rev`, so a figure that
    /// differs from the encoder's shows on the mock as on the bench: every speed
    /// scaled by their ratio (what `hopbench selftest` finds).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub encoder_counts_per_rev: Option<u32>,
}

/// All parameters of one robot file.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Params {
    /// Robot and asteroid.
    pub robot: RobotParams,
    /// DC motor.
    pub motor: MotorParams,
    /// Bench supply and controller.
    pub bench: BenchParams,
    /// The mock device's `[mock]` table, when the file has one (the mock runs on
    /// [`MockParams::default`] otherwise; see [`Params::mock_params`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mock: Option<MockParams>,
}

/// Why a parameter file was refused.
#[derive(Debug, thiserror::Error)]
pub enum ParamsError {
    /// The file could not be read.
    #[error("cannot read robot file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Not TOML, or a missing, unknown or mistyped field.
    #[error("{source_name}{}: {message}", line_suffix(*.line))]
    Syntax {
        /// File name (or the default's name).
        source_name: String,
        /// 1-based line of the problem, when known.
        line: Option<usize>,
        /// What was wrong, naming the field.
        message: String,
    },
    /// A field has a value that is not physical (negative mass, zero inertia, ...).
    #[error("{source_name}:{line}: field `{field}` = {value}: {reason}")]
    Invalid {
        /// File name.
        source_name: String,
        /// 1-based line of the field.
        line: usize,
        /// Qualified field name, e.g. `robot.platform_mass_kg`.
        field: String,
        /// The refused value.
        value: f64,
        /// Which range it must be in.
        reason: &'static str,
    },
    /// A `[mock]` field is out of its range.
    #[error("{source_name}{}: {source}", line_suffix(*.line))]
    Mock {
        /// File name.
        source_name: String,
        /// 1-based line of the field, when it can be found.
        line: Option<usize>,
        /// The field and its range.
        source: MockParamsError,
    },
}

fn line_suffix(line: Option<usize>) -> String {
    line.map(|l| format!(":{l}")).unwrap_or_default()
}

/// 1-based line of `key = ...` under the `[table]` header of `text`, if written so.
fn line_in_table(text: &str, table: &str, key: &str) -> Option<usize> {
    let header = format!("[{table}]");
    let mut inside = false;
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.starts_with('[') {
            inside = line == header;
        } else if inside
            && line
                .strip_prefix(key)
                .is_some_and(|rest| rest.trim_start().starts_with('='))
        {
            return Some(i + 1);
        }
    }
    None
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    robot: RawRobot,
    motor: RawMotor,
    bench: RawBench,
    mock: Option<MockParams>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRobot {
    gravity_m_s2: Spanned<f64>,
    escape_speed_m_s: Spanned<f64>,
    alpha_deg: Spanned<f64>,
    spike_length_m: Spanned<f64>,
    platform_mass_kg: Spanned<f64>,
    flywheel_mass_kg: Spanned<f64>,
    platform_inertia_kg_m2: Spanned<f64>,
    flywheel_inertia_kg_m2: Spanned<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMotor {
    inertia_kg_m2: Spanned<f64>,
    friction_n_m_s: Spanned<f64>,
    emf_constant_v_s_rad: Spanned<f64>,
    inductance_h: Spanned<f64>,
    resistance_ohm: Spanned<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBench {
    supply_voltage_v: Spanned<f64>,
    supply_current_limit_a: Spanned<f64>,
    sample_time_s: Spanned<f64>,
    #[serde(default)]
    encoder_counts_per_rev: Option<Spanned<u32>>,
}

/// Which values a field accepts.
#[derive(Clone, Copy)]
enum Range0 {
    /// Finite and > 0.
    Positive,
    /// Finite and >= 0.
    NonNegative,
    /// Strictly between 0 and 90 degrees.
    Angle,
}

struct Checker<'a> {
    text: &'a str,
    source_name: &'a str,
}

impl Checker<'_> {
    fn line_of(&self, span: Range<usize>) -> usize {
        let end = span.start.min(self.text.len());
        self.text[..end].bytes().filter(|&b| b == b'\n').count() + 1
    }

    fn get(
        &self,
        table: &str,
        name: &str,
        v: &Spanned<f64>,
        r: Range0,
    ) -> Result<f64, ParamsError> {
        let value = *v.get_ref();
        let reason = match r {
            Range0::Positive if !(value.is_finite() && value > 0.0) => {
                Some("must be finite and > 0")
            }
            Range0::NonNegative if !(value.is_finite() && value >= 0.0) => {
                Some("must be finite and >= 0")
            }
            Range0::Angle if !(value.is_finite() && value > 0.0 && value < 90.0) => {
                Some("must be an angle strictly between 0 and 90 degrees")
            }
            _ => None,
        };
        match reason {
            None => Ok(value),
            Some(reason) => Err(ParamsError::Invalid {
                source_name: self.source_name.to_string(),
                line: self.line_of(v.span()),
                field: format!("{table}.{name}"),
                value,
                reason,
            }),
        }
    }
}

impl Params {
    /// The compiled-in default: the paper's tables (`model/robot/default.toml`).
    pub fn default_paper() -> Params {
        Params::from_toml_str(DEFAULT_TOML, DEFAULT_SOURCE)
            .expect("the shipped default robot file is valid (checked by a unit test)")
    }

    /// Reads and validates a robot file.
    pub fn load(path: impl AsRef<Path>) -> Result<Params, ParamsError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ParamsError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Params::from_toml_str(&text, &path.display().to_string())
    }

    /// The file given with `--robot`, or the compiled-in default when there is none.
    pub fn load_or_default(path: Option<&Path>) -> Result<Params, ParamsError> {
        match path {
            Some(p) => Params::load(p),
            None => Ok(Params::default_paper()),
        }
    }

    /// Parses and validates robot-file text; `source_name` names it in errors.
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<Params, ParamsError> {
        let raw: RawFile = toml::from_str(text).map_err(|e| {
            let c = Checker { text, source_name };
            ParamsError::Syntax {
                source_name: source_name.to_string(),
                line: e.span().map(|s| c.line_of(s)),
                message: e.message().trim().to_string(),
            }
        })?;
        let c = Checker { text, source_name };
        use Range0::*;
        let r = &raw.robot;
        let robot = RobotParams {
            gravity_m_s2: c.get("robot", "gravity_m_s2", &r.gravity_m_s2, Positive)?,
            escape_speed_m_s: c.get("robot", "escape_speed_m_s", &r.escape_speed_m_s, Positive)?,
            alpha_deg: c.get("robot", "alpha_deg", &r.alpha_deg, Angle)?,
            spike_length_m: c.get("robot", "spike_length_m", &r.spike_length_m, Positive)?,
            platform_mass_kg: c.get("robot", "platform_mass_kg", &r.platform_mass_kg, Positive)?,
            flywheel_mass_kg: c.get("robot", "flywheel_mass_kg", &r.flywheel_mass_kg, Positive)?,
            platform_inertia_kg_m2: c.get(
                "robot",
                "platform_inertia_kg_m2",
                &r.platform_inertia_kg_m2,
                Positive,
            )?,
            flywheel_inertia_kg_m2: c.get(
                "robot",
                "flywheel_inertia_kg_m2",
                &r.flywheel_inertia_kg_m2,
                Positive,
            )?,
        };
        let m = &raw.motor;
        let motor = MotorParams {
            inertia_kg_m2: c.get("motor", "inertia_kg_m2", &m.inertia_kg_m2, Positive)?,
            friction_n_m_s: c.get("motor", "friction_n_m_s", &m.friction_n_m_s, NonNegative)?,
            emf_constant_v_s_rad: c.get(
                "motor",
                "emf_constant_v_s_rad",
                &m.emf_constant_v_s_rad,
                Positive,
            )?,
            inductance_h: c.get("motor", "inductance_h", &m.inductance_h, Positive)?,
            resistance_ohm: c.get("motor", "resistance_ohm", &m.resistance_ohm, Positive)?,
        };
        let b = &raw.bench;
        let bench = BenchParams {
            supply_voltage_v: c.get("bench", "supply_voltage_v", &b.supply_voltage_v, Positive)?,
            supply_current_limit_a: c.get(
                "bench",
                "supply_current_limit_a",
                &b.supply_current_limit_a,
                Positive,
            )?,
            sample_time_s: c.get("bench", "sample_time_s", &b.sample_time_s, Positive)?,
            encoder_counts_per_rev: match &b.encoder_counts_per_rev {
                Some(v) if *v.get_ref() == 0 => {
                    return Err(ParamsError::Invalid {
                        source_name: source_name.to_string(),
                        line: c.line_of(v.span()),
                        field: "bench.encoder_counts_per_rev".into(),
                        value: 0.0,
                        reason: "must be at least 1",
                    })
                }
                v => v.as_ref().map(|v| *v.get_ref()),
            },
        };
        if let Some(mock) = &raw.mock {
            mock.validate().map_err(|source| {
                let MockParamsError::Field { field, .. } = &source;
                ParamsError::Mock {
                    source_name: source_name.to_string(),
                    line: line_in_table(text, "mock", field),
                    source,
                }
            })?;
        }
        Ok(Params {
            robot,
            motor,
            bench,
            mock: raw.mock,
        })
    }

    /// Encoder counts per revolution the device's speed estimate is built on:
    /// `[bench] encoder_counts_per_rev`, or without it the mock's encoder
    /// (`[mock] counts_per_rev`, 1024 by default).
    pub fn encoder_counts_per_rev(&self) -> u32 {
        self.bench
            .encoder_counts_per_rev
            .unwrap_or(self.mock_params().counts_per_rev)
    }

    /// The mock device's parameters: the `[mock]` table, or the defaults without one.
    pub fn mock_params(&self) -> MockParams {
        self.mock.unwrap_or_default()
    }

    /// Sets the seed of the mock device's noise (creating the `[mock]` table with
    /// the defaults if there is none).
    pub fn set_mock_seed(&mut self, seed: u64) {
        self.mock.get_or_insert_with(MockParams::default).seed = seed;
    }

    /// The parameters as robot-file TOML, readable back by [`Params::from_toml_str`].
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("plain numeric tables always serialize to TOML")
    }
}

impl RobotParams {
    /// Energy transfer ratio eta = I_f / (I_p + m_p l^2) (hop4).
    pub fn eta(&self) -> f64 {
        self.flywheel_inertia_kg_m2 / self.pivot_inertia_kg_m2()
    }

    /// Inertia of the platform about the spike it pivots on, I_p + m_p l^2, kg m^2.
    pub fn pivot_inertia_kg_m2(&self) -> f64 {
        self.platform_inertia_kg_m2 + self.platform_mass_kg * self.spike_length_m.powi(2)
    }
}

impl Params {
    /// Largest braking torque the supply allows: current limit times K, N m.
    pub fn max_brake_torque_nm(&self) -> f64 {
        self.bench.supply_current_limit_a * self.motor.emf_constant_v_s_rad
    }

    /// Highest flywheel speed the motor reaches on the supply voltage, rad/s: the
    /// steady state of dC10, omega = K V / (K^2 + R b).
    pub fn max_motor_speed_rad_s(&self) -> f64 {
        let m = &self.motor;
        m.emf_constant_v_s_rad * self.bench.supply_voltage_v
            / (m.emf_constant_v_s_rad.powi(2) + m.resistance_ohm * m.friction_n_m_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_file_is_the_paper_table() {
        let p = Params::default_paper();
        assert_eq!(p.robot.gravity_m_s2, 77e-6);
        assert_eq!(p.motor.resistance_ohm, 11.36);
        assert_eq!(p.bench.supply_current_limit_a, 2.0);
        assert!((p.robot.eta() - 3.399e-3).abs() < 1e-6);
        assert!(p.mock.is_none());
    }

    #[test]
    fn round_trips_through_toml() {
        let mut p = Params::default_paper();
        p.robot.platform_mass_kg = 1.25;
        p.mock = Some(MockParams {
            current_noise_a: 0.5,
            ..MockParams::default()
        });
        let text = p.to_toml_string();
        assert_eq!(Params::from_toml_str(&text, "x").unwrap(), p);
        // Every seed survives, those above i64::MAX included.
        for seed in [0, 9, u64::MAX, 1 << 63] {
            p.set_mock_seed(seed);
            let back = Params::from_toml_str(&p.to_toml_string(), "x").unwrap();
            assert_eq!(back.mock_params().seed, seed);
            assert_eq!(back, p);
        }
    }

    #[test]
    fn the_encoder_figure_is_the_bench_s_or_else_the_mock_encoder_s() {
        let p = Params::default_paper();
        assert_eq!(p.encoder_counts_per_rev(), 1024);
        let text = format!("{DEFAULT_TOML}\n[mock]\ncounts_per_rev = 4096\n");
        let p = Params::from_toml_str(&text, "r.toml").unwrap();
        assert_eq!(p.encoder_counts_per_rev(), 4096);
        let text = DEFAULT_TOML.replace(
            "sample_time_s = 0.0005",
            "sample_time_s = 0.0005\nencoder_counts_per_rev = 2048",
        );
        let p = Params::from_toml_str(&text, "r.toml").unwrap();
        assert_eq!(p.bench.encoder_counts_per_rev, Some(2048));
        assert_eq!(p.encoder_counts_per_rev(), 2048);
        assert_eq!(Params::from_toml_str(&p.to_toml_string(), "x").unwrap(), p);
        let zero = DEFAULT_TOML.replace(
            "sample_time_s = 0.0005",
            "sample_time_s = 0.0005\nencoder_counts_per_rev = 0",
        );
        let e = Params::from_toml_str(&zero, "r.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("bench.encoder_counts_per_rev") && e.contains("at least 1"),
            "{e}"
        );
    }

    #[test]
    fn the_wiring_faults_are_mock_fields_and_checked() {
        let text = format!(
            "{DEFAULT_TOML}\n[mock]\nencoder_swapped = true\nmotor_leads_swapped = true\n\
             current_sensor_reversed = true\nemf_constant_factor = 1.2\nresistance_factor = 0.8\n"
        );
        let m = Params::from_toml_str(&text, "r.toml")
            .unwrap()
            .mock_params();
        assert!(m.encoder_swapped && m.motor_leads_swapped && m.current_sensor_reversed);
        assert_eq!((m.emf_constant_factor, m.resistance_factor), (1.2, 0.8));
        let bad = format!("{DEFAULT_TOML}\n[mock]\nresistance_factor = 20.0\n");
        let e = Params::from_toml_str(&bad, "r.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("resistance_factor") && e.contains("0.1 and 10"),
            "{e}"
        );
        let typo = format!("{DEFAULT_TOML}\n[mock]\nencoder_swaped = true\n");
        let e = Params::from_toml_str(&typo, "r.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("encoder_swaped"), "{e}");
    }

    #[test]
    fn the_mock_table_is_typed_with_defaults_for_what_it_omits() {
        let text = format!("{DEFAULT_TOML}\n[mock]\nseed = 9\ncounts_per_rev = 4096\n");
        let p = Params::from_toml_str(&text, "r.toml").unwrap();
        let m = p.mock.expect("a [mock] table");
        assert_eq!((m.seed, m.counts_per_rev), (9, 4096));
        assert_eq!(
            MockParams {
                seed: 9,
                counts_per_rev: 4096,
                ..MockParams::default()
            },
            m
        );
        assert_eq!(p.mock_params(), m);
        let mut none = Params::default_paper();
        assert_eq!(none.mock_params(), MockParams::default());
        none.set_mock_seed(5);
        assert_eq!(
            none.mock,
            Some(MockParams {
                seed: 5,
                ..MockParams::default()
            })
        );
    }

    #[test]
    fn an_unknown_mock_key_is_refused_by_name_and_line() {
        let text = format!("{DEFAULT_TOML}\n[mock]\nseed = 9\nnoise = 0.5\n");
        let line = text.lines().position(|l| l.starts_with("noise")).unwrap() + 1;
        let msg = Params::from_toml_str(&text, "r.toml")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("unknown field `noise`"), "{msg}");
        assert!(msg.starts_with(&format!("r.toml:{line}:")), "{msg}");
    }

    #[test]
    fn mock_fields_are_checked_by_type_and_range_with_the_field_named() {
        let with = |mock: &str| format!("{DEFAULT_TOML}\n[mock]\n{mock}\n");
        let err = Params::from_toml_str(&with("pwm_steps = 0"), "r.toml").unwrap_err();
        assert!(
            matches!(
                err,
                ParamsError::Mock {
                    source: MockParamsError::Field {
                        field: "pwm_steps",
                        ..
                    },
                    ..
                }
            ),
            "{err:?}"
        );
        let line = with("pwm_steps = 0")
            .lines()
            .position(|l| l == "pwm_steps = 0")
            .unwrap()
            + 1;
        let msg = err.to_string();
        assert!(
            msg.starts_with(&format!("r.toml:{line}: [mock] pwm_steps = 0 is invalid")),
            "{msg}"
        );
        let msg = Params::from_toml_str(
            &with("coulomb_friction_n_m = 0.01\nstatic_friction_n_m = 0.001"),
            "r.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(msg.contains("static_friction_n_m"), "{msg}");
        let msg = Params::from_toml_str(&with("counts_per_rev = \"many\""), "r.toml")
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("r.toml:") && msg.contains("invalid type"),
            "{msg}"
        );
        let msg = Params::from_toml_str(&with("counts_per_rev = -4"), "r.toml")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("r.toml:"), "{msg}");
    }

    #[test]
    fn negative_mass_is_refused_with_field_and_line() {
        let text = DEFAULT_TOML.replace("platform_mass_kg = 1.5", "platform_mass_kg = -1.5");
        let line = text
            .lines()
            .position(|l| l.starts_with("platform_mass_kg"))
            .unwrap()
            + 1;
        let err = Params::from_toml_str(&text, "r.toml").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("robot.platform_mass_kg"), "{msg}");
        assert!(msg.starts_with(&format!("r.toml:{line}:")), "{msg}");
    }

    #[test]
    fn zero_inertia_is_refused() {
        let text = DEFAULT_TOML.replace("\ninertia_kg_m2 = 3.42e-5", "\ninertia_kg_m2 = 0.0");
        let msg = Params::from_toml_str(&text, "r.toml")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("motor.inertia_kg_m2"), "{msg}");
    }

    #[test]
    fn unknown_field_is_refused_with_its_line() {
        let text = DEFAULT_TOML.replace("[motor]\n", "[motor]\nvoltage_v = 3.0\n");
        let line = text
            .lines()
            .position(|l| l.starts_with("voltage_v"))
            .unwrap()
            + 1;
        let err = Params::from_toml_str(&text, "r.toml").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("voltage_v"), "{msg}");
        assert!(msg.starts_with(&format!("r.toml:{line}:")), "{msg}");
    }

    #[test]
    fn missing_field_is_refused_by_name() {
        let text = DEFAULT_TOML.replace("resistance_ohm = 11.36\n", "");
        let msg = Params::from_toml_str(&text, "r.toml")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("resistance_ohm"), "{msg}");
        assert!(msg.contains("missing"), "{msg}");
    }

    #[test]
    fn mistyped_field_is_refused() {
        let text = DEFAULT_TOML.replace("alpha_deg = 45.0", "alpha_deg = \"45\"");
        let msg = Params::from_toml_str(&text, "r.toml")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("r.toml:"), "{msg}");
    }

    #[test]
    fn missing_file_names_the_path() {
        let msg = Params::load("/nonexistent/robot.toml")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("/nonexistent/robot.toml"), "{msg}");
    }

    #[test]
    fn motor_reach_is_the_dc10_steady_state() {
        let p = Params::default_paper();
        let m = &p.motor;
        let w = p.max_motor_speed_rad_s();
        // At steady state: J dw = -b w + K i = 0 and L di = -K w - R i + V = 0.
        let i = m.friction_n_m_s * w / m.emf_constant_v_s_rad;
        let residual =
            -m.emf_constant_v_s_rad * w - m.resistance_ohm * i + p.bench.supply_voltage_v;
        assert!(residual.abs() < 1e-9, "{residual}");
    }
}
