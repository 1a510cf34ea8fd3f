//! Live status of long work (`controller offline`, `table`, `bench`, `campaign`): on a terminal
//! an indicatif bar on stderr with the count, elapsed time, ETA and a message; elsewhere a plain
//! line every [`LINE_EVERY`] and one at the end; nothing when quiet. Safe to update from several
//! threads (the campaign's rayon workers).

use std::io::{IsTerminal, Write as _};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Interval of the plain status line off a terminal.
pub const LINE_EVERY: Duration = Duration::from_secs(5);

/// Where the status goes, decided once at the start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Display {
    Bar,
    Lines,
    Quiet,
}

impl Display {
    /// A bar when stderr is a terminal, lines otherwise, nothing when `quiet`.
    pub fn for_stderr(quiet: bool) -> Display {
        match (quiet, std::io::stderr().is_terminal()) {
            (true, _) => Display::Quiet,
            (false, true) => Display::Bar,
            (false, false) => Display::Lines,
        }
    }
}

/// One piece of work of `total` `unit`s (e.g. "steps", "runs").
pub struct Meter {
    who: String,
    unit: &'static str,
    total: u64,
    done: AtomicU64,
    started: Instant,
    bar: Option<indicatif::ProgressBar>,
    /// Off a terminal: when the last line was printed.
    last_line: Option<Mutex<Instant>>,
}

impl Meter {
    /// `who` leads every plain line ("controller offline").
    pub fn new(who: &str, unit: &'static str, total: u64, display: Display) -> Meter {
        let bar = (display == Display::Bar).then(|| {
            let b = indicatif::ProgressBar::new(total);
            let template = format!("{{bar:30}} {{pos}}/{{len}} {unit}, {{elapsed}} elapsed, ~{{eta}} left; {{msg}}");
            if let Ok(style) = indicatif::ProgressStyle::with_template(&template) {
                b.set_style(style);
            }
            b
        });
        let now = Instant::now();
        Meter { who: who.to_string(), unit, total, done: AtomicU64::new(0), started: now, bar, last_line: (display == Display::Lines).then(|| Mutex::new(now)) }
    }

    /// `done` of the total are finished; `message` (built only when shown) says what is going on.
    pub fn set(&self, done: u64, message: impl FnOnce() -> String) {
        self.done.store(done, Ordering::Relaxed);
        self.show(done, message);
    }

    /// One more finished (from any thread); the bar keeps its message.
    pub fn inc(&self) {
        let done = self.done.fetch_add(1, Ordering::Relaxed) + 1;
        match &self.bar {
            Some(b) => b.set_position(done.min(self.total)),
            None => self.line_if_due(done, String::new),
        }
    }

    fn show(&self, done: u64, message: impl FnOnce() -> String) {
        match &self.bar {
            Some(b) => {
                b.set_position(done.min(self.total));
                b.set_message(message());
            }
            None => self.line_if_due(done, message),
        }
    }

    fn line_if_due(&self, done: u64, message: impl FnOnce() -> String) {
        if let Some(last) = &self.last_line {
            let mut last = last.lock().unwrap_or_else(|e| e.into_inner());
            if last.elapsed() >= LINE_EVERY {
                *last = Instant::now();
                // never a panic on a closed or hung-up standard error (runtime::eprintln!)
                let _ = writeln!(std::io::stderr().lock(), "{}", self.line(done, &message()));
            }
        }
    }

    /// The plain status line.
    pub fn line(&self, done: u64, message: &str) -> String {
        let elapsed = self.started.elapsed().as_secs_f64();
        let done = done.min(self.total);
        let left = if done > 0 && done < self.total { format!(", ~{:.0} s left", elapsed * (self.total - done) as f64 / done as f64) } else { String::new() };
        let message = if message.is_empty() { String::new() } else { format!("; {message}") };
        format!("{}: {done}/{} {}, {elapsed:.1} s elapsed{left}{message}", self.who, self.total, self.unit)
    }

    /// Clears the bar; off a terminal prints the final line.
    pub fn finish(&self, message: &str) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        } else if self.last_line.is_some() {
            let _ = writeln!(std::io::stderr().lock(), "{}", self.line(self.done.load(Ordering::Relaxed), message));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_line_counts_estimates_what_is_left_and_clamps_to_the_total() {
        let m = Meter::new("controller offline", "steps", 200, Display::Quiet);
        let line = m.line(50, "mass x1");
        assert!(line.starts_with("controller offline: 50/200 steps, ") && line.contains(" s left; mass x1"), "{line}");
        let done = m.line(250, "");
        assert!(done.starts_with("controller offline: 200/200 steps, ") && !done.contains("left") && !done.ends_with("; "), "{done}");
        assert!(!m.line(0, "").contains("left"));
    }

    #[test]
    fn increments_from_many_threads_are_all_counted() {
        let m = Meter::new("campaign", "runs", 1000, Display::Quiet);
        std::thread::scope(|s| {
            for _ in 0..4 {
                s.spawn(|| (0..250).for_each(|_| m.inc()));
            }
        });
        assert_eq!(m.done.load(Ordering::Relaxed), 1000);
    }
}
