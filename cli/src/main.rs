//! `hopbench`: the command line of the INAHOPPER flywheel-brake bench.
//!
//! Parsing and dispatch live in [`commands`]; the one shutdown signal of every
//! command in [`shutdown`]; this file only turns an error into a message and an exit
//! code. Standard output goes through [`output`], which a closed pipe cannot
//! crash.
use std::process::ExitCode;

#[macro_use]
mod output;
mod commands;
mod shutdown;

fn main() -> ExitCode {
    match commands::main() {
        Ok(_) if output::failed() => ExitCode::from(2),
        Ok(code) => code,
        Err(err) => {
            eprintln!("hopbench: error: {err:#}");
            ExitCode::from(2)
        }
    }
}
