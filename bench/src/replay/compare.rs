//! Campaigns compared side by side: each folder (a campaign, possibly flown with
//! another controller or planner) is replayed on its own ([`super::score_paths`]) and
//! its summary rows are set beside the others' per (slope, target): mean, spread,
//! relative error, pass rate, settle timeouts, tracking error and braking time
//! against the plan. Each column is labelled by its folder and, when the recordings'
//! run metadata names it ([`RunLabels`]), by its controller.
//!
//! Only cells every folder flew are compared; the others are listed per folder as
//! missing. Refused: fewer than two folders, a path that is not a folder, a folder
//! without recordings or without any readable hop, and folders with no cell in
//! common (naming the cells each one lacks).
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use comfy_table::{presets::UTF8_FULL_CONDENSED, Table};
use serde::Serialize;
use serde_json::{json, Value};

use hopbench_recording::metadata::{read_run_metadata, RunLabels};

use super::report::{opt, pct, signed_pct, trim, Report, SummaryRow};
use super::{score_paths, ReplayError, ReplayOptions};

/// Why a comparison could not be made.
#[derive(Debug, thiserror::Error)]
pub enum CompareError {
    /// Fewer than two folders were given.
    #[error("--compare needs at least two folders of campaigns, got {0}")]
    TooFew(usize),
    /// A path given is not a folder.
    #[error("--compare compares folders of campaigns: {0} is not a folder")]
    NotAFolder(PathBuf),
    /// The same folder was given twice.
    #[error("folder {0} is given twice")]
    Repeated(PathBuf),
    /// A folder could not be replayed (the error names the path).
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// A folder's recordings hold no hop experiment (none could be read, or none has a
    /// slope and a target).
    #[error("folder {0} holds no readable hop experiment (slope and target) to compare")]
    NoHops(PathBuf),
    /// No (slope, target) was flown by every folder.
    #[error("the folders' grids do not overlap: no (slope, target) is in every folder; {0}")]
    NoCommonCell(String),
}

/// One (slope, target) cell of a grid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Cell {
    /// Surface slope, deg.
    pub slope_deg: f64,
    /// Target distance, m.
    pub target_m: f64,
}

impl Cell {
    /// Group key in thousandths, as the report groups.
    fn key(self) -> (i64, i64) {
        (
            (self.slope_deg * 1000.0).round() as i64,
            (self.target_m * 1000.0).round() as i64,
        )
    }

    /// `15 deg / 50 m`.
    pub fn name(self) -> String {
        format!("{} deg / {} m", trim(self.slope_deg), trim(self.target_m))
    }
}

/// One folder of the comparison.
#[derive(Debug, Clone)]
pub struct Column {
    /// Its label: the folder's name (its whole path when two folders share a name).
    pub label: String,
    /// The folder.
    pub folder: PathBuf,
    /// The controllers its recordings name, each with how many recordings name it
    /// (one entry when the folder was flown with one controller).
    pub controllers: Vec<(RunLabels, usize)>,
    /// Its replay.
    pub report: Report,
}

impl Column {
    /// The controller kind, when every recording that names one names the same.
    pub fn controller_kind(&self) -> Option<String> {
        let kinds: BTreeSet<&str> = self
            .controllers
            .iter()
            .filter_map(|(l, _)| l.controller_kind.as_deref())
            .collect();
        match kinds.len() {
            0 => None,
            1 => kinds.into_iter().next().map(str::to_string),
            _ => Some(format!(
                "mixed: {}",
                kinds.into_iter().collect::<Vec<_>>().join(", ")
            )),
        }
    }

    /// The controller's gains, when every recording that has them has the same.
    pub fn controller_gains(&self) -> Option<String> {
        let gains: BTreeSet<&str> = self
            .controllers
            .iter()
            .filter_map(|(l, _)| l.controller_gains.as_deref())
            .collect();
        match gains.len() {
            1 => gains.into_iter().next().map(str::to_string),
            0 => None,
            n => Some(format!("{n} different sets")),
        }
    }

    /// The label with the controller kind, when recorded: `folder (integral)`.
    pub fn title(&self) -> String {
        match self.controller_kind() {
            Some(k) => format!("{} ({k})", self.label),
            None => self.label.clone(),
        }
    }
}

/// Per cell, every column's summary row, in column order.
#[derive(Debug, Clone)]
pub struct ComparedCell {
    /// The cell.
    pub cell: Cell,
    /// One summary row per column.
    pub rows: Vec<SummaryRow>,
}

/// The comparison of two or more folders.
#[derive(Debug, Clone)]
pub struct Comparison {
    /// The folders, in the order given.
    pub columns: Vec<Column>,
    /// The cells every folder flew, slopes descending, targets ascending.
    pub cells: Vec<ComparedCell>,
    /// Per column, the cells another folder flew and it did not.
    pub missing: Vec<Vec<Cell>>,
}

/// Replays each folder of `folders` and compares them cell by cell.
///
/// Errors: see [`CompareError`].
pub fn compare(folders: &[PathBuf], options: &ReplayOptions) -> Result<Comparison, CompareError> {
    if folders.len() < 2 {
        return Err(CompareError::TooFew(folders.len()));
    }
    for (i, f) in folders.iter().enumerate() {
        if !f.exists() {
            return Err(ReplayError::Missing { path: f.clone() }.into());
        }
        if !f.is_dir() {
            return Err(CompareError::NotAFolder(f.clone()));
        }
        let same = |g: &PathBuf| match (f.canonicalize(), g.canonicalize()) {
            (Ok(a), Ok(b)) => a == b,
            _ => f == g,
        };
        if folders[..i].iter().any(same) {
            return Err(CompareError::Repeated(f.clone()));
        }
    }
    let names: Vec<String> = folders.iter().map(|f| folder_name(f)).collect();
    let mut columns = Vec::with_capacity(folders.len());
    for (folder, name) in folders.iter().zip(&names) {
        let report = score_paths(std::slice::from_ref(folder), options)?;
        if report.summary.is_empty() {
            return Err(CompareError::NoHops(folder.clone()));
        }
        let shared = names.iter().filter(|n| *n == name).count() > 1;
        columns.push(Column {
            label: if shared {
                folder.display().to_string()
            } else {
                name.clone()
            },
            folder: folder.clone(),
            controllers: controllers(&report),
            report,
        });
    }
    let grids: Vec<BTreeMap<(i64, i64), Cell>> = columns
        .iter()
        .map(|c| {
            c.report
                .summary
                .iter()
                .map(|r| {
                    let cell = Cell {
                        slope_deg: r.slope_deg,
                        target_m: r.target_m,
                    };
                    (cell.key(), cell)
                })
                .collect()
        })
        .collect();
    let mut union: BTreeMap<(i64, i64), Cell> = BTreeMap::new();
    for g in &grids {
        union.extend(g.iter().map(|(k, c)| (*k, *c)));
    }
    let missing: Vec<Vec<Cell>> = grids
        .iter()
        .map(|g| {
            union
                .iter()
                .filter(|(k, _)| !g.contains_key(k))
                .map(|(_, c)| *c)
                .collect()
        })
        .collect();
    let mut common: Vec<Cell> = union
        .iter()
        .filter(|(k, _)| grids.iter().all(|g| g.contains_key(k)))
        .map(|(_, c)| *c)
        .collect();
    if common.is_empty() {
        return Err(CompareError::NoCommonCell(missing_text(&columns, &missing)));
    }
    common.sort_by(|a, b| {
        b.slope_deg
            .total_cmp(&a.slope_deg)
            .then(a.target_m.total_cmp(&b.target_m))
    });
    let cells = common
        .into_iter()
        .map(|cell| ComparedCell {
            cell,
            rows: columns
                .iter()
                .map(|c| {
                    c.report
                        .summary
                        .iter()
                        .find(|r| {
                            Cell {
                                slope_deg: r.slope_deg,
                                target_m: r.target_m,
                            }
                            .key()
                                == cell.key()
                        })
                        .cloned()
                        .expect("a common cell is in every grid")
                })
                .collect(),
        })
        .collect();
    Ok(Comparison {
        columns,
        cells,
        missing,
    })
}

/// The last component of a folder's path (the whole path when it has none).
fn folder_name(folder: &Path) -> String {
    folder
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| folder.display().to_string())
}

/// The distinct controller labels of a report's readable recordings, with counts.
/// A file whose metadata cannot be read counts as naming no controller.
fn controllers(report: &Report) -> Vec<(RunLabels, usize)> {
    let mut seen: Vec<(RunLabels, usize)> = Vec::new();
    for f in &report.files {
        let labels = read_run_metadata(&f.stats.path)
            .ok()
            .flatten()
            .map(|run| RunLabels::from_run(&run))
            .unwrap_or_default();
        match seen.iter_mut().find(|(l, _)| *l == labels) {
            Some((_, n)) => *n += 1,
            None => seen.push((labels, 1)),
        }
    }
    seen
}

/// Keys of the older `controller` metadata that are limits and settings, not gains.
const NOT_GAINS: [&str; 6] = [
    "max_current_a",
    "max_speed_rad_s",
    "max_voltage_v",
    "sample_time_s",
    "telemetry_decimation",
    "watchdog_timeout_ms",
];

/// Gains for a line of text: a JSON object's numeric entries other than limits and
/// settings, to 4 significant digits (`g 0.01223, k1 -0.03611`); anything else as is.
pub fn short_gains(raw: &str) -> String {
    let Ok(Value::Object(map)) = serde_json::from_str::<Value>(raw) else {
        return raw.to_string();
    };
    let parts: Vec<String> = map
        .iter()
        .filter(|(k, _)| !NOT_GAINS.contains(&k.as_str()))
        .filter_map(|(k, v)| Some(format!("{k} {}", significant(v.as_f64()?))))
        .collect();
    if parts.is_empty() {
        raw.to_string()
    } else {
        parts.join(", ")
    }
}

/// `v` to 4 significant digits.
fn significant(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return v.to_string();
    }
    let digits = (3 - v.abs().log10().floor() as i32).max(0) as usize;
    format!("{v:.digits$}")
}

/// `A lacks 0 deg / 10 m; B lacks 15 deg / 50 m, ...` for the columns that lack any.
fn missing_text(columns: &[Column], missing: &[Vec<Cell>]) -> String {
    columns
        .iter()
        .zip(missing)
        .filter(|(_, m)| !m.is_empty())
        .map(|(c, m)| {
            format!(
                "{} lacks {}",
                c.label,
                m.iter().map(|c| c.name()).collect::<Vec<_>>().join(", ")
            )
        })
        .collect::<Vec<_>>()
        .join("; ")
}

impl Comparison {
    /// Lines on what the comparison left out: cells not in every folder, and each
    /// folder's file notes (unreadable, cut or damaged recordings).
    pub fn notes(&self) -> Vec<String> {
        let mut notes = Vec::new();
        if self.missing.iter().any(|m| !m.is_empty()) {
            notes.push(format!(
                "cells not in every folder are left out: {}",
                missing_text(&self.columns, &self.missing)
            ));
        }
        for c in &self.columns {
            notes.extend(
                c.report
                    .file_notes()
                    .into_iter()
                    .map(|n| format!("{}: {n}", c.label)),
            );
        }
        notes
    }

    /// Whether some recording of some folder could not be read at all.
    pub fn has_unreadable(&self) -> bool {
        self.columns.iter().any(|c| !c.report.unreadable.is_empty())
    }

    /// The human comparison: one line per folder, then per slope a table with one
    /// row per (target, folder).
    pub fn render_table(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(out, "compared:");
        for c in &self.columns {
            let r = &c.report;
            let gains = c
                .controller_gains()
                .map(|g| format!(", gains {}", short_gains(&g)))
                .unwrap_or_default();
            let _ = writeln!(
                out,
                "  {}: {}{gains}; {} experiments, {} scored, pass rate {}, {} settle timeouts",
                c.title(),
                c.folder.display(),
                r.experiments.len(),
                r.scored(),
                pct(r.overall_pass_rate()),
                r.settle_timeouts()
            );
        }
        let mut by_slope: BTreeMap<i64, Vec<&ComparedCell>> = BTreeMap::new();
        for c in &self.cells {
            by_slope.entry(c.cell.key().0).or_default().push(c);
        }
        for cells in by_slope.values().rev() {
            let mut t = Table::new();
            t.load_preset(UTF8_FULL_CONDENSED);
            t.set_header([
                "Target Distance",
                "campaign",
                "n",
                "Mean Distance",
                "Std Deviation",
                "Relative Error",
                "pass rate",
                "settle timeouts",
                "tracking rms [rad/s]",
                "tracking peak [rad/s]",
                "dt vs plan",
            ]);
            for cell in cells {
                for (i, (r, c)) in cell.rows.iter().zip(&self.columns).enumerate() {
                    t.add_row([
                        if i == 0 {
                            format!("{} m", trim(cell.cell.target_m))
                        } else {
                            String::new()
                        },
                        c.title(),
                        r.n.to_string(),
                        r.mean_m.map(|v| format!("{v:.1} m")).unwrap_or("-".into()),
                        r.std_m.map(|v| format!("±{v:.1} m")).unwrap_or("-".into()),
                        pct(r.rel_error),
                        pct(r.pass_rate),
                        r.settle_timeouts.to_string(),
                        opt(r.tracking_rms_rad_s, 2),
                        opt(r.tracking_peak_rad_s, 2),
                        signed_pct(r.brake_time_vs_plan),
                    ]);
                }
            }
            let _ = writeln!(
                out,
                "\nSurface slope beta = {} deg",
                trim(cells[0].cell.slope_deg)
            );
            let _ = writeln!(out, "{t}");
        }
        for n in self.notes() {
            let _ = writeln!(out, "note: {n}");
        }
        out
    }

    /// The JSON comparison: `columns` (label, folder, controller, overall figures),
    /// `cells` (per cell, one summary row per column, each with its label) and
    /// `missing` (per column, the cells left out).
    pub fn to_json(&self) -> Value {
        let columns: Vec<Value> = self
            .columns
            .iter()
            .map(|c| {
                let r = &c.report;
                json!({
                    "label": c.label,
                    "folder": c.folder,
                    "controller_kind": c.controller_kind(),
                    "controller_gains": c.controller_gains(),
                    "controllers": c.controllers.iter().map(|(l, n)| json!({
                        "controller_kind": l.controller_kind,
                        "controller_gains": l.controller_gains,
                        "recordings": n,
                    })).collect::<Vec<_>>(),
                    "experiments": r.experiments.len(),
                    "scored": r.scored(),
                    "pass_rate": r.overall_pass_rate(),
                    "settle_timeouts": r.settle_timeouts(),
                    "unreadable": r.unreadable,
                })
            })
            .collect();
        let cells: Vec<Value> = self
            .cells
            .iter()
            .map(|cell| {
                let rows: Vec<Value> = cell
                    .rows
                    .iter()
                    .zip(&self.columns)
                    .map(|(r, c)| {
                        let mut v = serde_json::to_value(r).unwrap_or(Value::Null);
                        v["label"] = json!(c.label);
                        v
                    })
                    .collect();
                json!({
                    "slope_deg": cell.cell.slope_deg,
                    "target_m": cell.cell.target_m,
                    "columns": rows,
                })
            })
            .collect();
        let missing: Vec<Value> = self
            .columns
            .iter()
            .zip(&self.missing)
            .map(|(c, m)| json!({"label": c.label, "cells": m}))
            .collect();
        let (model, tolerance) = self
            .columns
            .first()
            .map(|c| (c.report.model.as_str(), c.report.tolerance))
            .unwrap_or(("", 0.0));
        json!({
            "model": model,
            "tolerance": tolerance,
            "hopbench_version": env!("CARGO_PKG_VERSION"),
            "columns": columns,
            "cells": cells,
            "missing": missing,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hopbench_recording::measurement::Settle;
    use hopbench_recording::synthetic::{write_recording_with_run, SyntheticExperiment};

    /// A folder `name` holding one recording per cell of `cells` (slope, target),
    /// flown by a controller of `kind` (none: metadata without the kind key).
    fn folder(root: &Path, name: &str, cells: &[(f64, f64)], kind: Option<&str>) -> PathBuf {
        let dir = root.join(name);
        std::fs::create_dir_all(&dir).unwrap();
        let mut run = BTreeMap::from([(
            "controller".to_string(),
            r#"{"k1":-0.0246,"k2":-9.4392,"g":0.0229,"sample_time_s":0.0005}"#.to_string(),
        )]);
        if let Some(k) = kind {
            run.insert("controller_kind".into(), k.into());
        }
        for (i, &(slope, target)) in cells.iter().enumerate() {
            let mut e = SyntheticExperiment::new(&format!("e{i}"), slope, target, 150.0, 0.3);
            e.settle = if i % 2 == 0 {
                Settle::Timeout
            } else {
                Settle::Settled
            };
            write_recording_with_run(&dir.join(format!("e{i}.mcap")), &[e], 64 * 1024, Some(&run))
                .unwrap();
        }
        dir
    }

    fn opts() -> ReplayOptions {
        ReplayOptions {
            threads: Some(1),
            ..ReplayOptions::default()
        }
    }

    #[test]
    fn common_cells_side_by_side_and_the_rest_named_missing() {
        let root = tempfile::tempdir().unwrap();
        let a = folder(
            root.path(),
            "a",
            &[(0.0, 10.0), (15.0, 50.0)],
            Some("paper"),
        );
        let b = folder(
            root.path(),
            "b",
            &[(15.0, 50.0), (0.0, 10.0), (0.0, 30.0)],
            None,
        );
        let cmp = compare(&[a.clone(), b.clone()], &opts()).unwrap();
        assert_eq!(cmp.columns.len(), 2);
        assert_eq!(cmp.columns[0].title(), "a (paper)");
        assert_eq!(cmp.columns[1].title(), "b");
        assert_eq!(
            cmp.columns[1].controller_gains().map(|g| short_gains(&g)),
            Some("g 0.02290, k1 -0.02460, k2 -9.439".into())
        );
        let cells: Vec<(f64, f64)> = cmp
            .cells
            .iter()
            .map(|c| (c.cell.slope_deg, c.cell.target_m))
            .collect();
        assert_eq!(cells, [(15.0, 50.0), (0.0, 10.0)]);
        // Each column's own row: a flew 0/10 first (a timeout), b second (settled).
        let ten = &cmp.cells[1];
        assert_eq!(ten.rows[0].settle_timeouts, 1);
        assert_eq!(ten.rows[1].settle_timeouts, 0);
        assert_eq!(cmp.missing[0].len(), 1);
        assert!(cmp.missing[1].is_empty());
        let notes = cmp.notes().join("\n");
        assert!(notes.contains("a lacks 0 deg / 30 m"), "{notes}");
        let v = cmp.to_json();
        assert_eq!(v["columns"][0]["controller_kind"], "paper");
        assert_eq!(v["columns"][1]["controller_kind"], Value::Null);
        assert_eq!(v["cells"][1]["columns"][1]["label"], "b");
        assert_eq!(v["cells"][1]["columns"][0]["settle_timeouts"], 1);
        assert_eq!(v["missing"][0]["cells"][0]["target_m"], 30.0);
        let table = cmp.render_table();
        assert!(table.contains("a (paper)") && table.contains("settle timeouts"));
    }

    #[test]
    fn a_folder_flown_with_two_kinds_says_so() {
        let root = tempfile::tempdir().unwrap();
        let a = folder(root.path(), "a", &[(0.0, 10.0)], Some("paper"));
        let extra = folder(root.path(), "x", &[(0.0, 10.0)], Some("integral"));
        std::fs::rename(extra.join("e0.mcap"), a.join("e9.mcap")).unwrap();
        let b = folder(root.path(), "b", &[(0.0, 10.0)], Some("integral"));
        let cmp = compare(&[a, b], &opts()).unwrap();
        assert_eq!(
            cmp.columns[0].controller_kind().as_deref(),
            Some("mixed: integral, paper")
        );
        assert_eq!(
            cmp.columns[1].controller_kind().as_deref(),
            Some("integral")
        );
    }

    #[test]
    fn folders_without_a_common_cell_are_refused_naming_what_each_lacks() {
        let root = tempfile::tempdir().unwrap();
        let a = folder(root.path(), "a", &[(0.0, 10.0)], None);
        let b = folder(root.path(), "b", &[(15.0, 50.0)], None);
        let e = compare(&[a, b], &opts()).unwrap_err();
        let text = e.to_string();
        assert!(matches!(e, CompareError::NoCommonCell(_)), "{e}");
        assert!(
            text.contains("a lacks 15 deg / 50 m") && text.contains("b lacks 0 deg / 10 m"),
            "{text}"
        );
    }

    #[test]
    fn bad_folder_sets_are_refused_clearly() {
        let root = tempfile::tempdir().unwrap();
        let a = folder(root.path(), "a", &[(0.0, 10.0)], None);
        assert!(matches!(
            compare(std::slice::from_ref(&a), &opts()),
            Err(CompareError::TooFew(1))
        ));
        let file = a.join("e0.mcap");
        assert!(matches!(
            compare(&[a.clone(), file], &opts()),
            Err(CompareError::NotAFolder(_))
        ));
        assert!(matches!(
            compare(&[a.clone(), a.clone()], &opts()),
            Err(CompareError::Repeated(_))
        ));
        let empty = root.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        let e = compare(&[a.clone(), empty], &opts()).unwrap_err();
        assert!(e.to_string().contains("holds no .mcap recordings"), "{e}");
        let missing = root.path().join("nowhere");
        let e = compare(&[a.clone(), missing], &opts()).unwrap_err();
        assert!(e.to_string().contains("no such file or folder"), "{e}");
        // Recordings, but no hop among them.
        let not_hops = root.path().join("not-hops");
        std::fs::create_dir(&not_hops).unwrap();
        let mut e = SyntheticExperiment::new("x", 0.0, 10.0, 100.0, 0.2);
        e.slope_deg = None;
        e.target_m = None;
        write_recording_with_run(&not_hops.join("x.mcap"), &[e], 64 * 1024, None).unwrap();
        assert!(matches!(
            compare(&[a, not_hops], &opts()),
            Err(CompareError::NoHops(_))
        ));
    }

    #[test]
    fn gains_print_short_and_unknown_text_as_is() {
        assert_eq!(
            short_gains(r#"{"k1":-0.036110870,"g":0.0122325,"max_voltage_v":24.0}"#),
            "g 0.01223, k1 -0.03611"
        );
        assert_eq!(short_gains("K = [1, 2]"), "K = [1, 2]");
        assert_eq!(
            short_gains(r#"{"max_voltage_v":24.0}"#),
            r#"{"max_voltage_v":24.0}"#
        );
    }
}
