//! Shared helpers of the end-to-end tests: locating and running the built binary.
#![allow(dead_code)]
use std::path::PathBuf;
use std::process::{Command, Output};

/// Path of the `hopbench` binary in the build directory of this test executable
/// (`target/<profile>/deps/e2e-*` -> `target/<profile>/hopbench`).
pub fn hopbench_path() -> PathBuf {
    let exe = std::env::current_exe().expect("path of the test executable");
    let mut dir = exe
        .parent()
        .expect("test executable has a directory")
        .to_path_buf();
    if dir.ends_with("deps") {
        dir.pop();
    }
    dir.join(format!("hopbench{}", std::env::consts::EXE_SUFFIX))
}

/// A `Command` for the built `hopbench` binary; panics with a clear message if it is
/// missing (build it with `cargo build -p hopbench`).
pub fn hopbench() -> Command {
    let path = hopbench_path();
    assert!(
        path.is_file(),
        "the hopbench binary is missing at {}: run `cargo build -p hopbench` first",
        path.display()
    );
    Command::new(path)
}

/// Runs `hopbench` with `args` and returns its output.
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

/// A fresh empty directory under the build directory for one test's files.
pub fn scratch_dir(name: &str) -> PathBuf {
    let dir = hopbench_path()
        .parent()
        .expect("build directory")
        .join("e2e-scratch")
        .join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create scratch directory");
    dir
}
