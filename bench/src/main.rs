//! `hopbench`: the command line of the INAHOPPER flywheel-brake bench.
//!
//! Parsing and dispatch live in the library ([`hopbench::cli`]); this file only turns
//! an error into a message and an exit code.
use std::process::ExitCode;

fn main() -> ExitCode {
    // Like other Unix tools, end quietly when the reader of our output goes away
    // (`hopbench jobs | head -1`) instead of panicking on a broken pipe.
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    match hopbench::cli::main() {
        Ok(code) => code,
        Err(err) => {
            eprintln!("hopbench: error: {err:#}");
            ExitCode::from(2)
        }
    }
}
