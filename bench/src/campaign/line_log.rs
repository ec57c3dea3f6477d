//! Line logs: files of one JSON record a line, appended and synced one record at a
//! time (a campaign's journal, the daemon's queue). A crash can leave the last line
//! torn; these routines read such a log line by line and cut the torn tail before
//! appending again, so both logs treat it alike.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader};
use std::path::Path;

/// One line of a log as read.
pub struct LogLine<'a> {
    /// 1-based line number, for errors that name it.
    pub number: usize,
    /// The line's bytes without its newline.
    pub text: &'a [u8],
    /// Whether its newline reached the disk: a record without it was never
    /// acknowledged and is cut off like a torn one.
    pub complete: bool,
    /// Whether it is the file's last line (only the last may be torn).
    pub last: bool,
    /// Bytes it takes in the file, newline included: what to cut if it is torn.
    pub bytes: usize,
}

/// Reads the log at `path` a line at a time, handing each to `visit`; `io_err` maps
/// a read error (the file could not be opened or read).
pub fn read_lines<E>(
    path: &Path,
    io_err: impl Fn(std::io::Error) -> E,
    mut visit: impl FnMut(LogLine<'_>) -> Result<(), E>,
) -> Result<(), E> {
    let mut reader = BufReader::with_capacity(1 << 16, File::open(path).map_err(&io_err)?);
    let mut buf = Vec::new();
    let mut number = 0;
    loop {
        buf.clear();
        let bytes = reader.read_until(b'\n', &mut buf).map_err(&io_err)?;
        if bytes == 0 {
            return Ok(());
        }
        number += 1;
        let complete = buf.last() == Some(&b'\n');
        let last = !complete || reader.fill_buf().map_err(&io_err)?.is_empty();
        let text = if complete {
            &buf[..bytes - 1]
        } else {
            &buf[..]
        };
        visit(LogLine {
            number,
            text,
            complete,
            last,
            bytes,
        })?;
    }
}

/// Opens a line log for appending after cutting its last `torn_bytes` (a record a
/// crash left unterminated) and syncing the cut, so that the next record starts on a
/// line of its own.
pub fn open_append_cutting(path: &Path, torn_bytes: u64) -> std::io::Result<File> {
    if torn_bytes > 0 {
        let file = OpenOptions::new().write(true).open(path)?;
        let len = file.metadata()?.len();
        file.set_len(len - torn_bytes)?;
        file.sync_all()?;
    }
    OpenOptions::new().append(true).open(path)
}
