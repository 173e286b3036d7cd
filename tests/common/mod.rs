//! What the command-line tests share: `swslam` run as a child process with a time limit
//! (one still running past it fails the test: it hangs), and directory snapshots.

#![allow(dead_code)] // each test file uses its own part

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The time limit of a run that should take seconds.
pub const LIMIT: Duration = Duration::from_secs(180);

/// A running `swslam` whose output is read as it comes, so that it never blocks on a full
/// pipe. Killed when dropped.
pub struct Running {
    child: Child,
    stdout: Option<JoinHandle<Vec<u8>>>,
    stderr: Option<JoinHandle<Vec<u8>>>,
    args: String,
}

/// The binary under test: this build's, or the one `SWSLAM_TEST_BIN` names (to check that
/// these tests fail on another build, say an older one).
pub fn binary() -> std::path::PathBuf {
    std::env::var_os("SWSLAM_TEST_BIN")
        .map(Into::into)
        .unwrap_or_else(|| env!("CARGO_BIN_EXE_swslam").into())
}

/// Starts `swslam args`.
pub fn spawn(args: &[&str]) -> Running {
    let mut child = Command::new(binary())
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    fn drain(mut r: impl std::io::Read + Send + 'static) -> JoinHandle<Vec<u8>> {
        std::thread::spawn(move || {
            let mut v = Vec::new();
            let _ = r.read_to_end(&mut v);
            v
        })
    }
    Running {
        stdout: child.stdout.take().map(drain),
        stderr: child.stderr.take().map(drain),
        child,
        args: args.join(" "),
    }
}

impl Running {
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    pub fn signal(&self, signal: i32) {
        // SAFETY: kill(2) on the child's PID, which is ours until we wait for it.
        assert_eq!(unsafe { libc::kill(self.child.id() as i32, signal) }, 0);
    }

    /// Waits for the child at most `limit`; one still running then is killed, and the test
    /// fails: it hangs.
    pub fn wait(mut self, limit: Duration) -> Output {
        let start = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return Output {
                    status,
                    stdout: self
                        .stdout
                        .take()
                        .map_or_else(Vec::new, |h| h.join().unwrap()),
                    stderr: self
                        .stderr
                        .take()
                        .map_or_else(Vec::new, |h| h.join().unwrap()),
                };
            }
            if start.elapsed() > limit {
                let _ = self.child.kill();
                let _ = self.child.wait();
                let err = self
                    .stderr
                    .take()
                    .map_or_else(Vec::new, |h| h.join().unwrap());
                panic!(
                    "`swslam {}` still ran after {limit:?}: it hangs. stderr:\n{}",
                    self.args,
                    String::from_utf8_lossy(&err)
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Runs `swslam args` with a time limit.
pub fn swslam(args: &[&str], limit: Duration) -> Output {
    spawn(args).wait(limit)
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Waits until `done` holds, at most `limit`.
pub fn wait_until(limit: Duration, what: &str, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < limit, "waited {limit:?} for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Every entry under `dir` (hidden ones too) with its bytes (empty for directories).
pub fn snapshot(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in entries {
        let e = e.unwrap();
        let name = e.file_name().to_string_lossy().into_owned();
        if e.path().is_dir() {
            for (inner, bytes) in snapshot(&e.path()) {
                out.insert(format!("{name}/{inner}"), bytes);
            }
            out.insert(format!("{name}/"), Vec::new());
        } else {
            out.insert(name, std::fs::read(e.path()).unwrap());
        }
    }
    out
}

pub fn names(dir: &Path) -> Vec<String> {
    snapshot(dir).into_keys().collect()
}
