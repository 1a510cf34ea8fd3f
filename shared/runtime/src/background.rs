//! File writes off the control loop's thread.
//!
//! The loops rewrite `summary.json` every 50 periods so that a killed process leaves a recent
//! one. Done on the loop thread, the atomic replace (write a temporary file, rename it over
//! the old one) occasionally blocked for 0.1-0.6 s on this VM's ext4 (the rename of a file over
//! an existing one starts its writeback), and the plant skipped up to 58 periods at exactly
//! those checkpoints. [`FileWriter`] hands the text to a writer thread instead: `offer` never
//! waits for I/O (it replaces a pending, not yet started write: the newest content wins), and
//! `finish` waits for the last write, so the final summary, written after it, is never
//! overwritten by a late checkpoint.

use std::path::PathBuf;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};

use crate::files::ReplaceError;
use std::thread::JoinHandle;

pub use crate::files::write_atomic;

#[derive(Default)]
struct Slot {
    pending: Option<(PathBuf, String)>,
    closed: bool,
    /// The first failed background write.
    error: Option<Arc<ReplaceError>>,
}

#[derive(Default)]
struct Shared {
    slot: Mutex<Slot>,
    wake: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Slot> {
        self.slot.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Why the file writer refused an offer or its last write failed.
#[derive(Debug, Clone, thiserror::Error)]
pub enum WriterError {
    /// An earlier background write failed (the first failure, for every later call).
    #[error(transparent)]
    Write(Arc<ReplaceError>),
    #[error("the file writer is finished")]
    Finished,
    #[error("the file writer thread panicked")]
    Panicked,
}

/// A writer thread for whole-file atomic rewrites.
pub struct FileWriter {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    /// Offers replaced by a newer one before their write started.
    pub superseded: u64,
}

impl FileWriter {
    /// Starts the writer thread (named `name`).
    pub fn spawn(name: &str) -> std::io::Result<FileWriter> {
        let shared = Arc::new(Shared::default());
        let s = shared.clone();
        let thread = std::thread::Builder::new().name(name.into()).spawn(move || {
            // file I/O must never compete with the loop at its real-time priority
            let _ = crate::rt::demote_current_thread();
            loop {
                let job = {
                    let mut slot = s.lock();
                    while slot.pending.is_none() && !slot.closed {
                        slot = s.wake.wait(slot).unwrap_or_else(|p| p.into_inner());
                    }
                    match slot.pending.take() {
                        Some(job) => job,
                        None => return,
                    }
                };
                // the I/O happens without the lock: an offer meanwhile only fills the slot
                if let Err(e) = crate::files::replace_file(&job.0, &job.1) {
                    s.lock().error.get_or_insert_with(|| Arc::new(e));
                }
            }
        })?;
        Ok(FileWriter { shared, thread: Some(thread), superseded: 0 })
    }

    /// Hands `text` for `path` to the writer thread; never waits for I/O. `Err` when an
    /// earlier background write failed (the caller treats it as a failed write) or after
    /// [`finish`](Self::finish).
    pub fn offer(&mut self, path: PathBuf, text: String) -> Result<(), WriterError> {
        let mut slot = self.shared.lock();
        if let Some(e) = &slot.error {
            return Err(WriterError::Write(e.clone()));
        }
        if slot.closed {
            return Err(WriterError::Finished);
        }
        if slot.pending.replace((path, text)).is_some() {
            self.superseded += 1;
        }
        drop(slot);
        self.shared.wake.notify_one();
        Ok(())
    }

    /// Writes what is pending, stops the thread; `Err` with the first failure.
    pub fn finish(&mut self) -> Result<(), WriterError> {
        self.shared.lock().closed = true;
        self.shared.wake.notify_one();
        if let Some(t) = self.thread.take() {
            t.join().map_err(|_| WriterError::Panicked)?;
        }
        self.shared.lock().error.clone().map_or(Ok(()), |e| Err(WriterError::Write(e)))
    }
}

impl Drop for FileWriter {
    fn drop(&mut self) {
        let _ = self.finish();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(tag: &str) -> testkit::TempDir {
        testkit::TempDir::new(tag)
    }

    #[test]
    fn the_newest_offer_is_on_disk_after_finish() {
        let d = scratch("last");
        let p = d.join("summary.json");
        let mut w = FileWriter::spawn("test-writer").unwrap();
        for i in 0..1000 {
            w.offer(p.clone(), format!("{{\"i\": {i}}}\n")).unwrap();
        }
        w.finish().unwrap();
        // whole files only, and the newest content wins even when older ones were skipped
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "{\"i\": 999}\n");
        assert!(!d.join("summary.json.tmp").exists());
        // after finish, an offer is refused rather than lost silently
        assert!(w.offer(p.clone(), "x".into()).is_err());

    }

    #[test]
    fn a_failed_write_is_reported() {
        let d = scratch("fail");
        let mut w = FileWriter::spawn("test-writer").unwrap();
        w.offer(d.join("no-such-dir").join("summary.json"), "{}".into()).unwrap();
        let e = w.finish().unwrap_err();
        assert!(matches!(&e, WriterError::Write(w) if w.path.ends_with("no-such-dir/summary.json")), "{e}");

    }
}
