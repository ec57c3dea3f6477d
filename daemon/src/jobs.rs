//! Checking a submitted job before it is queued, so a bad request is refused at once
//! with its reason (and, for a campaign file, its line) rather than failing later.

use hopbench_bench::campaign::file::MAX_SLOPE_DEG;
use hopbench_bench::campaign::Campaign;

use super::api::JobSpec;

fn positive(name: &str, v: f64) -> Result<(), String> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(format!("{name} must be a finite number above 0, not {v}"))
    }
}

fn slope(v: f64) -> Result<(), String> {
    if v.is_finite() && v.abs() <= MAX_SLOPE_DEG {
        Ok(())
    } else {
        Err(format!(
            "slope {v} deg is out of the range -{MAX_SLOPE_DEG}..{MAX_SLOPE_DEG} deg"
        ))
    }
}

/// Checks a job; the error says what is wrong.
pub fn validate(spec: &JobSpec) -> Result<(), String> {
    match spec {
        JobSpec::Campaign { path, toml } => {
            if !path.is_absolute() {
                return Err(format!(
                    "campaign path {} must be absolute (robot files resolve against it)",
                    path.display()
                ));
            }
            Campaign::parse(toml, path)
                .map(|_| ())
                .map_err(|e| e.to_string())
        }
        JobSpec::Brake {
            omega_rad_s,
            brake_time_s,
            slope_deg,
            distance_m,
        } => match (omega_rad_s, brake_time_s, slope_deg, distance_m) {
            (Some(w), Some(t), None, None) => {
                positive("omega_rad_s", *w)?;
                positive("brake_time_s", *t)
            }
            (None, None, Some(s), Some(d)) => {
                slope(*s)?;
                positive("distance_m", *d)
            }
            _ => Err(
                "a brake needs either omega_rad_s and brake_time_s, or slope_deg and \
                 distance_m to plan them"
                    .into(),
            ),
        },
        JobSpec::Traverse {
            distance_m,
            tolerance_m,
            slope_deg,
            max_hop_m,
        } => {
            positive("distance_m", *distance_m)?;
            positive("tolerance_m", *tolerance_m)?;
            slope(*slope_deg)?;
            if let Some(m) = max_hop_m {
                positive("max_hop_m", *m)?;
            }
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn brakes_need_a_full_pair_of_parameters() {
        let ok = JobSpec::Brake {
            omega_rad_s: Some(300.0),
            brake_time_s: Some(0.2),
            slope_deg: None,
            distance_m: None,
        };
        validate(&ok).unwrap();
        let half = JobSpec::Brake {
            omega_rad_s: Some(300.0),
            brake_time_s: None,
            slope_deg: None,
            distance_m: None,
        };
        assert!(validate(&half).unwrap_err().contains("brake_time_s"));
        let neg = JobSpec::Brake {
            omega_rad_s: Some(-1.0),
            brake_time_s: Some(0.2),
            slope_deg: None,
            distance_m: None,
        };
        assert!(validate(&neg).unwrap_err().contains("omega_rad_s"));
    }

    #[test]
    fn traverses_refuse_slopes_out_of_range() {
        let t = JobSpec::Traverse {
            distance_m: 385.0,
            tolerance_m: 5.0,
            slope_deg: 31.0,
            max_hop_m: None,
        };
        assert!(validate(&t).unwrap_err().contains("slope 31"));
        let ok = JobSpec::Traverse {
            distance_m: 385.0,
            tolerance_m: 5.0,
            slope_deg: 0.0,
            max_hop_m: None,
        };
        validate(&ok).unwrap();
    }

    #[test]
    fn a_bad_campaign_file_is_refused_with_its_line() {
        let c = JobSpec::Campaign {
            path: "/c/bad.toml".into(),
            toml:
                "name = \"x\"\nslopes_deg = [0]\ndistances_m = [10]\nrepetitions = 1\nbogus = 3\n"
                    .into(),
        };
        let e = validate(&c).unwrap_err();
        assert!(e.contains("bogus") && e.contains('5'), "{e}");
        let rel = JobSpec::Campaign {
            path: "bad.toml".into(),
            toml: String::new(),
        };
        assert!(validate(&rel).unwrap_err().contains("absolute"));
    }
}
