//! SIGINT and SIGTERM: the run stops, its temporary files go, the process exits with
//! `128 + signal` (130, 143) and one line on stderr.
//!
//! A thread waits for the signals (through `signal-hook`'s self-pipe, so nothing runs in
//! the signal handler itself). On a signal it removes every temporary path registered with
//! [`register`] (a staging directory, a lock file, a directory the run created, a file
//! being written) and exits. Nothing needs to stop cooperatively: every output is written
//! under a temporary name, so removing those names is all it takes to leave the output
//! directory as it was.
//!
//! Publishing a finished set of outputs runs in [`publish`], which holds the same lock
//! as the cleanup: a signal that arrives while the files are being renamed into place waits
//! until they all are, so a signal never leaves a mix of two runs behind.

use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard, PoisonError};

/// A temporary path and how to remove it.
#[derive(Debug, Clone, PartialEq)]
pub enum Temporary {
    /// A file.
    File(PathBuf),
    /// A directory and everything in it.
    Tree(PathBuf),
    /// A directory the run created, removed only if nothing else is left in it.
    EmptyDir(PathBuf),
}

impl Temporary {
    fn remove(&self) {
        let _ = match self {
            Temporary::File(p) => std::fs::remove_file(p),
            Temporary::Tree(p) => std::fs::remove_dir_all(p),
            Temporary::EmptyDir(p) => std::fs::remove_dir(p),
        };
    }
}

/// What a signal removes, by registration.
struct Registry {
    next: u64,
    entries: Vec<(u64, String, Vec<Temporary>)>,
}

static REGISTRY: Mutex<Registry> = Mutex::new(Registry {
    next: 0,
    entries: Vec::new(),
});

fn registry() -> MutexGuard<'static, Registry> {
    // A panic elsewhere must not stop the cleanup.
    REGISTRY.lock().unwrap_or_else(PoisonError::into_inner)
}

/// A registration: while it lives, a signal removes its paths, the last added first (a
/// directory's contents before the directory). Dropping it
/// unregisters them (the owner removed them itself, or published them).
#[derive(Debug)]
pub struct Registration(u64);

impl Drop for Registration {
    fn drop(&mut self) {
        registry().entries.retain(|(id, _, _)| *id != self.0);
    }
}

/// Registers `paths` for removal on a signal; `what` names the output they stand for in the
/// exit message (e.g. the output directory; empty for scratch space of no concern).
pub fn register(what: impl Into<String>, paths: Vec<Temporary>) -> Registration {
    let mut r = registry();
    r.next += 1;
    let id = r.next;
    r.entries.push((id, what.into(), paths));
    Registration(id)
}

/// Adds a path to a registration (a file created after it).
pub fn add(registration: &Registration, path: Temporary) {
    if let Some(entry) = registry()
        .entries
        .iter_mut()
        .find(|(id, _, _)| *id == registration.0)
    {
        entry.2.push(path);
    }
}

/// Runs `f`, the publishing of a registration's outputs, with signals held back: a signal
/// that arrives meanwhile is handled when `f` returns. If `f` succeeds, the registration's
/// paths are no longer temporary (they were published or removed by `f`) and are forgotten
/// before any signal is handled.
pub fn publish<T, E>(
    registration: &Registration,
    f: impl FnOnce() -> Result<T, E>,
) -> Result<T, E> {
    let mut held = registry();
    let result = f();
    if result.is_ok() {
        held.entries.retain(|(id, _, _)| *id != registration.0);
    }
    result
}

/// Runs `f`, a cleanup of temporary paths, with signals held back (so that the cleanup and
/// a signal's do not interleave).
pub fn quietly<T>(f: impl FnOnce() -> T) -> T {
    let _held = registry();
    f()
}

/// Starts the thread that handles SIGINT and SIGTERM (once; later calls do nothing).
pub fn install() -> std::io::Result<()> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    static INSTALLED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    if INSTALLED.swap(true, std::sync::atomic::Ordering::SeqCst) {
        return Ok(());
    }
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM])?;
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            if let Some(signal) = signals.forever().next() {
                let name = if signal == SIGINT {
                    "SIGINT"
                } else {
                    "SIGTERM"
                };
                let r = registry();
                let mut left = Vec::new();
                for (_, what, paths) in &r.entries {
                    paths.iter().rev().for_each(Temporary::remove);
                    if !what.is_empty() {
                        left.push(what.clone());
                    }
                }
                let tail = if left.is_empty() {
                    String::new()
                } else {
                    format!("; nothing was written ({} left as it was)", left.join(", "))
                };
                exit_line(&format!("error: interrupted by {name}{tail}"));
                std::process::exit(128 + signal);
            }
        })?;
    Ok(())
}

/// Prints the last line, first clearing a progress bar drawn on a terminal.
fn exit_line(line: &str) {
    use std::io::{IsTerminal as _, Write as _};
    let mut err = std::io::stderr().lock();
    if err.is_terminal() {
        let _ = write!(err, "\r\x1b[2K");
    }
    let _ = writeln!(err, "{line}");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn registrations_are_removed_by_the_cleanup_and_forgotten_when_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let tree = dir.path().join("staging");
        std::fs::create_dir(&tree).unwrap();
        std::fs::write(tree.join("a"), "x").unwrap();
        let file = dir.path().join("f.partial");
        std::fs::write(&file, "y").unwrap();
        let kept = dir.path().join("kept");
        std::fs::create_dir(&kept).unwrap();
        std::fs::write(kept.join("user file"), "z").unwrap();

        let r = register("out", vec![Temporary::EmptyDir(kept.clone())]);
        add(&r, Temporary::Tree(tree.clone()));
        add(&r, Temporary::File(file.clone()));
        let paths = {
            let reg = registry();
            let (_, what, paths) = reg.entries.iter().find(|(id, _, _)| *id == r.0).unwrap();
            assert_eq!(what, "out");
            paths.clone()
        };
        paths.iter().rev().for_each(Temporary::remove);
        assert!(!tree.exists() && !file.exists());
        // A directory that still holds something is not removed.
        assert!(kept.join("user file").exists());
        let id = r.0;
        drop(r);
        assert!(registry().entries.iter().all(|(i, _, _)| *i != id));
    }
}
