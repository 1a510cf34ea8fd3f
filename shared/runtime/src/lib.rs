//! What every process of the loop needs around its pure core: the iceoryx2 endpoint and its
//! domain (root directory, prefix, repair after kills), real-time set-up, signals, the files a
//! run reads and writes, a writer thread, rate-limited logs, network namespaces for two-host
//! tests, fault-injection options, systemd notifications, a counting allocator, and what every
//! command line shares (choice parsers, the exit-code list).
/// `eprintln!` and `eprint!` that never panic. std's panic when standard error cannot be
/// written (a pipe whose reader went away, as in `2>&1 | head -1`, or a terminal that hung
/// up), and that panic ended a run before its outputs were written. A message that nobody can
/// read is dropped instead. Each crate that prints takes them with
/// `#[macro_use] extern crate runtime;` at its root, which shadows std's in all its modules
/// (here, the definitions coming before the modules do).
#[macro_export]
macro_rules! eprintln {
    ($($arg:tt)*) => {{
        use ::std::io::Write as _;
        let _ = ::std::writeln!(::std::io::stderr().lock(), $($arg)*);
    }};
}

/// See [`eprintln!`].
#[macro_export]
macro_rules! eprint {
    ($($arg:tt)*) => {{
        use ::std::io::Write as _;
        let _ = ::std::write!(::std::io::stderr().lock(), $($arg)*);
    }};
}

/// `println!` and `print!` that never panic (std's panic when standard output cannot be
/// written), for a command's data on standard output: tables, TOML, summaries. A reader that
/// went away (`| head -3`) is no failure; any other (a full disk under `> file`) is kept for
/// [`stdout::finish`], which the binary calls last, so that the command exits 1 instead of
/// reporting success with its output cut. Taken like `eprintln!` above.
#[macro_export]
macro_rules! println {
    () => {
        $crate::stdout::print(::std::format_args!(""), true)
    };
    ($($arg:tt)*) => {
        $crate::stdout::print(::std::format_args!($($arg)*), true)
    };
}

/// See [`println!`].
#[macro_export]
macro_rules! print {
    ($($arg:tt)*) => {
        $crate::stdout::print(::std::format_args!($($arg)*), false)
    };
}

pub mod alloc_count;
pub mod background;
pub mod cli;
pub mod faults;
pub mod files;
pub mod iox_domain;
pub mod ipc;
pub mod log_limit;
pub mod netns;
pub mod notify;
pub mod rt;
pub mod runs;
pub mod signals;
pub mod stdout;

// The unit tests count allocations (the endpoint's hot path makes none but iceoryx2's one per
// publish): this crate's test binary uses the one counting allocator.
#[cfg(test)]
#[global_allocator]
static ALLOCATOR: alloc_count::CountingAllocator = alloc_count::CountingAllocator;
