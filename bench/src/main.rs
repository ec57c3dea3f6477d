//! `hopbench`: the command line of the INAHOPPER flywheel-brake bench.
//!
//! Parsing and dispatch live in the library ([`hopbench::cli`]); this file only turns
//! an error into a message and an exit code.
use std::process::ExitCode;

fn main() -> ExitCode {
    match hopbench::cli::main() {
        Ok(code) => code,
        Err(err) => {
            eprintln!("hopbench: error: {err:#}");
            ExitCode::from(2)
        }
    }
}
