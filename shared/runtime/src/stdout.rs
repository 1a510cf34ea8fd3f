//! Standard output for a command's data (see [`crate::println!`]): writes never panic; the
//! first failure other than a reader that went away is kept until [`finish`].

use std::io::{self, Write};
use std::sync::Mutex;

static FAILURE: Mutex<Option<io::Error>> = Mutex::new(None);

/// Writes `args` (and a newline) to standard output, keeping a failure for [`finish`].
pub fn print(args: std::fmt::Arguments, newline: bool) {
    let mut out = io::stdout().lock();
    let written = out.write_fmt(args).and_then(|()| if newline { out.write_all(b"\n") } else { Ok(()) });
    if let Err(e) = written {
        keep(e);
    }
}

/// A reader that went away (EPIPE) is nobody left to read: not a failure of the command.
fn keep(e: io::Error) {
    if e.kind() == io::ErrorKind::BrokenPipe {
        return;
    }
    let mut first = FAILURE.lock().unwrap_or_else(|p| p.into_inner());
    first.get_or_insert(e);
}

/// Flushes standard output (std would drop a failure of its last flush at exit) and returns
/// the first failure to write it, other than a reader that went away.
pub fn finish() -> Result<(), io::Error> {
    if let Err(e) = io::stdout().lock().flush() {
        keep(e);
    }
    match FAILURE.lock().unwrap_or_else(|p| p.into_inner()).take() {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// A command's exit code once its standard output is flushed: `code`, or 1 (an I/O failure)
/// when the command otherwise succeeded but its output could not be written; the failure is
/// reported on stderr as `<program>: writing to standard output: ...`.
pub fn exit_code_with_output_written(program: &str, code: u8) -> u8 {
    match finish() {
        Ok(()) => code,
        Err(e) => {
            eprintln!("{program}: writing to standard output: {e}");
            if code == 0 {
                1
            } else {
                code
            }
        }
    }
}
