//! Scoring results written back next to the recordings, as JSON.
//!
//! `run.mcap` gets `run.mcap.replay.json`: the hopbench version, model, tolerance and
//! robot parameters used, what reading the file found, and its experiments with the
//! same rows as the `--json` report. It is written to a temporary name and renamed, so
//! a reader never sees half a sidecar.
use std::path::{Path, PathBuf};

use serde_json::json;

use super::{report::Report, ReplayError};

/// The sidecar path of `recording`.
pub fn sidecar_path(recording: &Path) -> PathBuf {
    let mut name = recording.as_os_str().to_owned();
    name.push(".replay.json");
    PathBuf::from(name)
}

/// Writes one sidecar per recording of `report`; returns the paths written.
///
/// Errors: a sidecar cannot be written (the error names it).
pub fn write_sidecars(
    report: &Report,
    params: &hopbench_model::params::Params,
) -> Result<Vec<PathBuf>, ReplayError> {
    let all = report.to_json();
    let empty = Vec::new();
    let rows = all["experiments"].as_array().unwrap_or(&empty);
    let details = all["details"].as_array().unwrap_or(&empty);
    let mut written = Vec::new();
    for file in &report.files {
        let path = &file.stats.path;
        let mut experiments = Vec::new();
        let mut detail = Vec::new();
        for (i, e) in report.experiments.iter().enumerate() {
            if &e.file == path {
                experiments.push(rows[i].clone());
                detail.push(details[i].clone());
            }
        }
        let doc = json!({
            "recording": path,
            "hopbench_version": env!("CARGO_PKG_VERSION"),
            "model": report.model.as_str(),
            "tolerance": report.tolerance,
            "robot": params,
            "read": file.stats,
            "experiments": experiments,
            "details": detail,
        });
        let target = sidecar_path(path);
        let mut tmp = target.as_os_str().to_owned();
        tmp.push(".tmp");
        let tmp = PathBuf::from(tmp);
        let text = serde_json::to_string_pretty(&doc).map_err(|e| ReplayError::Write {
            path: target.clone(),
            source: e.into(),
        })?;
        std::fs::write(&tmp, text)
            .and_then(|()| std::fs::rename(&tmp, &target))
            .map_err(|e| ReplayError::Write {
                path: target.clone(),
                source: e.into(),
            })?;
        written.push(target);
    }
    Ok(written)
}
