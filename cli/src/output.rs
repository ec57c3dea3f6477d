//! Standard output that a closed pipe cannot crash: `hopbench design | head -1`.
//!
//! `println!` panics when a write fails (rc 101, "failed printing to stdout: Broken
//! pipe"). Every command prints through [`outln!`] and [`out!`] instead. When the
//! reader has gone (`EPIPE`), the rest of the output is dropped without a word and
//! the command ends as it would have (a flight still stops its motor and finishes
//! its recording), as ripgrep and the classic Unix tools end quietly. Any other
//! write error (a full disk behind a redirection) is reported once on stderr and
//! makes the command exit with status 2 once it is done.
use std::io::{ErrorKind, Write};
use std::sync::atomic::{AtomicBool, Ordering};

static CLOSED: AtomicBool = AtomicBool::new(false);
static FAILED: AtomicBool = AtomicBool::new(false);

/// Writes `args` (and a newline when `newline`) to stdout, unless it was closed.
pub fn write(args: std::fmt::Arguments<'_>, newline: bool) {
    write_to(&mut std::io::stdout().lock(), args, newline);
}

/// [`write`] on any writer (tests give it one that fails as a closed pipe does).
fn write_to(out: &mut impl Write, args: std::fmt::Arguments<'_>, newline: bool) {
    if CLOSED.load(Ordering::Relaxed) {
        return;
    }
    let written = out.write_fmt(args).and_then(|()| {
        if newline {
            out.write_all(b"\n")
        } else {
            Ok(())
        }
    });
    if let Err(e) = written {
        CLOSED.store(true, Ordering::Relaxed);
        if e.kind() != ErrorKind::BrokenPipe {
            FAILED.store(true, Ordering::Relaxed);
            eprintln!("hopbench: cannot write to standard output: {e}");
        }
    }
}

/// Whether a write to stdout failed for another reason than a closed pipe.
pub fn failed() -> bool {
    FAILED.load(Ordering::Relaxed)
}

/// `print!` that survives a closed stdout ([`crate::output`]).
macro_rules! out {
    ($($arg:tt)*) => {
        $crate::output::write(format_args!($($arg)*), false)
    };
}

/// `println!` that survives a closed stdout ([`crate::output`]).
macro_rules! outln {
    () => {
        $crate::output::write(format_args!(""), true)
    };
    ($($arg:tt)*) => {
        $crate::output::write(format_args!($($arg)*), true)
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A writer whose reader has gone.
    struct ClosedPipe;

    impl Write for ClosedPipe {
        fn write(&mut self, _: &[u8]) -> std::io::Result<usize> {
            Err(ErrorKind::BrokenPipe.into())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn a_closed_pipe_drops_the_rest_of_the_output_without_failing() {
        let mut seen = Vec::new();
        write_to(&mut seen, format_args!("first {}", 1), true);
        assert_eq!(seen, b"first 1\n");
        write_to(&mut ClosedPipe, format_args!("lost"), true);
        assert!(!failed(), "a closed pipe is not a failure");
        // Nothing more is written, wherever stdout would go.
        write_to(&mut seen, format_args!("after"), true);
        assert_eq!(seen, b"first 1\n");
    }
}
