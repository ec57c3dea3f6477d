//! `hopbench`: the command line of the INAHOPPER flywheel-brake bench.
use std::process::ExitCode;

fn main() -> ExitCode {
    ExitCode::SUCCESS
}
