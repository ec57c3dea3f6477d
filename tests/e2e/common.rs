//! Shared helpers of the end-to-end tests: running the built command line.
#![allow(dead_code)]
use std::path::PathBuf;
use std::process::{Command, Output};

use serde_json::Value;

/// Path of the command line under test: the `hopbench` package's own binary (these
/// tests are that package's `e2e` test target), so cargo rebuilds it before every run.
pub fn hopbench_path() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_hopbench"))
}

/// A `Command` for the command line; panics with a clear message if it is missing.
pub fn hopbench() -> Command {
    let path = hopbench_path();
    assert!(
        path.is_file(),
        "the hopbench command line is missing at {}: build with `cargo test -p hopbench --test e2e`",
        path.display()
    );
    Command::new(path)
}

/// Runs the command line with `args` and returns its output.
pub fn run(args: &[&str]) -> Output {
    hopbench().args(args).output().expect("hopbench runs")
}

/// Standard output as text.
pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Standard error as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A fresh empty directory for one test's files (under the system temp directory).
pub fn scratch_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir()
        .join("hopbench-e2e")
        .join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create scratch directory");
    dir
}

/// `brake --device mock --plan --distance 100 --slope 15 --json` with `extra` flags,
/// then `replay --json` of the file it wrote: (brake's JSON, replay's JSON).
pub fn brake_then_replay(name: &str, extra: &[&str]) -> (Value, Value) {
    let dir = scratch_dir(name);
    let out = dir.join("hop.mcap");
    let mut args = vec![
        "brake",
        "--device",
        "mock",
        "--plan",
        "--distance",
        "100",
        "--slope",
        "15",
        "--json",
        "--out",
    ];
    args.push(out.to_str().unwrap());
    args.extend_from_slice(extra);
    let o = run(&args);
    assert!(o.status.code().is_some(), "{}", stderr(&o));
    let brake: Value = serde_json::from_str(&stdout(&o)).expect("brake JSON");
    let o = run(&["replay", "--json", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let replay: Value = serde_json::from_str(&stdout(&o)).expect("replay JSON");
    let _ = std::fs::remove_dir_all(&dir);
    (brake, replay)
}
