//! Faults: a full disk, a signal, a second run into the same directory, a viewer that hangs
//! or goes away. Each either publishes complete outputs or leaves the output directory as it
//! was, exits with a clear line and never hangs: every child process here has a time limit,
//! and one still running past it fails the test.
//!
//! The full-disk tests mount a small tmpfs (which needs root, as in CI) and skip with a
//! message where that is impossible.

mod common;
#[path = "common/rrd.rs"]
mod rrd;

use common::{names, snapshot, spawn, stderr, swslam, wait_until, Running, LIMIT};
use std::collections::BTreeMap;
use std::io::{Read as _, Write as _};
use std::net::TcpListener;
use std::os::unix::process::CommandExt as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

const SEED: &str = "experiments/seed.toml";

/// A file under `dir` (at any depth) whose name contains `needle` and that is not one of
/// `published`: a file a run is writing, however it names it while it does.
fn being_written(dir: &Path, needle: &str, published: &[PathBuf]) -> Option<PathBuf> {
    for e in std::fs::read_dir(dir).ok()?.flatten() {
        let path = e.path();
        if path.is_dir() {
            if let Some(found) = being_written(&path, needle, published) {
                return Some(found);
            }
        } else if e.file_name().to_string_lossy().contains(needle) && !published.contains(&path) {
            return Some(path);
        }
    }
    None
}

/// A tmpfs of a given size mounted on a temporary directory, unmounted on drop.
struct Tmpfs {
    dir: tempfile::TempDir,
}

impl Tmpfs {
    /// Mounts one, or says why the test is skipped and returns `None`.
    fn mount(size: &str, test: &str) -> Option<Self> {
        let dir = tempfile::tempdir().unwrap();
        let mounted = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir.path())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if mounted {
            Some(Self { dir })
        } else {
            eprintln!("skipping {test}: cannot mount a tmpfs here (it takes root)");
            None
        }
    }

    fn path(&self) -> &Path {
        self.dir.path()
    }

    fn free(&self) -> u64 {
        let path = std::ffi::CString::new(self.path().as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: statvfs(3) on a valid C string and a zeroed struct it fills in.
        let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
        assert_eq!(unsafe { libc::statvfs(path.as_ptr(), &mut s) }, 0);
        s.f_bavail as u64 * s.f_frsize as u64
    }

    /// Fills the filesystem with `filler` until about `free` bytes are left.
    fn leave_free(&self, free: u64) {
        let fill = self.free().saturating_sub(free);
        let mut f = std::fs::File::create(self.path().join("filler")).unwrap();
        f.write_all(&vec![0u8; fill as usize]).unwrap();
        f.sync_all().unwrap();
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(self.dir.path()).status();
    }
}

/// Asserts that a run failed on the full disk with one line naming a file of `out`, and
/// left nothing in the filesystem but the `filler`.
fn assert_failed_on_full_disk(o: &Output, fs: &Tmpfs, out: &Path) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert_eq!(err.lines().count(), 1, "one line: {err}");
    assert!(
        err.starts_with(&format!("error: cannot write {}/", out.display()))
            && err.contains("No space left on device"),
        "{err}"
    );
    let left: Vec<_> = names(fs.path())
        .into_iter()
        .filter(|n| n != "filler")
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}

#[test]
fn a_full_disk_fails_the_run_cleanly_and_leaves_nothing_behind() {
    let Some(fs) = Tmpfs::mount(
        "2m",
        "a_full_disk_fails_the_run_cleanly_and_leaves_nothing_behind",
    ) else {
        return;
    };
    // The three cases: with the whole 2 MB free, with 64 KiB and with 250 KiB.
    for (free, name, args) in [
        (None, "a", &["ablate", SEED][..]),
        (Some(64), "m", &["montecarlo", SEED, "--runs", "4"][..]),
        (
            Some(250),
            "f",
            &["run", SEED, "--variant", "frontend_only"][..],
        ),
    ] {
        let _ = std::fs::remove_file(fs.path().join("filler"));
        if let Some(kib) = free {
            fs.leave_free(kib * 1024);
        }
        let out = fs.path().join(name);
        let mut args = args.to_vec();
        args.extend(["--quiet", "--out", out.to_str().unwrap()]);
        let o = swslam(&args, LIMIT);
        assert_failed_on_full_disk(&o, &fs, &out);
    }
}

#[test]
fn a_full_disk_never_publishes_a_truncated_recording_over_an_earlier_run() {
    let Some(fs) = Tmpfs::mount(
        "2m",
        "a_full_disk_never_publishes_a_truncated_recording_over_an_earlier_run",
    ) else {
        return;
    };
    let out = fs.path().join("g");
    let dir = out.to_str().unwrap();
    let earlier = swslam(
        &["run", SEED, "--steps", "5", "--quiet", "--out", dir],
        LIMIT,
    );
    assert!(earlier.status.success(), "{}", stderr(&earlier));
    let before = snapshot(&out);
    assert_eq!(
        before.len(),
        7,
        "one recording per variant, summary.csv and run.json: {:?}",
        before.keys()
    );
    // Room for the first recordings, not for all.
    fs.leave_free(348 * 1024);
    let o = swslam(&["run", SEED, "--force", "--quiet", "--out", dir], LIMIT);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("No space left on device"),
        "{}",
        stderr(&o)
    );
    assert!(
        snapshot(&out) == before,
        "the earlier run changed: {:?}",
        names(&out)
    );
}

#[test]
fn a_single_file_that_cannot_be_written_leaves_no_temporary_file() {
    let Some(fs) = Tmpfs::mount(
        "1m",
        "a_single_file_that_cannot_be_written_leaves_no_temporary_file",
    ) else {
        return;
    };
    let work = tempfile::tempdir().unwrap();
    let exported = work.path().join("g2o");
    let o = swslam(
        &[
            "export",
            SEED,
            "--format",
            "g2o",
            "--steps",
            "40",
            "--out",
            exported.to_str().unwrap(),
        ],
        LIMIT,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let g2o = exported.join("seed.g2o");
    fs.leave_free(0);
    let solved = fs.path().join("solved.g2o");
    let o = swslam(
        &[
            "solve",
            g2o.to_str().unwrap(),
            "--out",
            solved.to_str().unwrap(),
        ],
        LIMIT,
    );
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("No space left on device"),
        "{}",
        stderr(&o)
    );
    // The trajectories of `export --format tum` are a set in one directory.
    let tum = fs.path().join("tum");
    let o = swslam(
        &[
            "export",
            SEED,
            "--format",
            "tum",
            "--variant",
            "window_prior",
            "--steps",
            "40",
            "--out",
            tum.to_str().unwrap(),
        ],
        LIMIT,
    );
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert_eq!(names(fs.path()), ["filler"]);
}

/// Runs `ablate` over an earlier run in a fresh directory and returns it with that run's
/// snapshot, the running child and its staging directory, once it is well into its second
/// variant.
fn ablate_over_an_earlier_run(dir: &Path) -> (BTreeMap<String, Vec<u8>>, Running) {
    let out = dir.to_str().unwrap();
    let earlier = swslam(
        &["ablate", SEED, "--steps", "10", "--quiet", "--out", out],
        LIMIT,
    );
    assert!(earlier.status.success(), "{}", stderr(&earlier));
    let before = snapshot(dir);
    // A long run: the full batch over 3000 steps takes minutes.
    let child = spawn(&[
        "ablate", SEED, "--steps", "3000", "--force", "--quiet", "--out", out,
    ]);
    let published = [dir.join("full_batch.rrd")];
    wait_until(LIMIT, "the run to reach its second variant", || {
        being_written(dir, "full_batch.rrd", &published).is_some()
    });
    (before, child)
}

#[test]
fn sigint_and_sigterm_stop_the_run_and_leave_the_directory_as_it_was() {
    for (signal, name, code) in [
        (libc::SIGINT, "SIGINT", 130),
        (libc::SIGTERM, "SIGTERM", 143),
    ] {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("out");
        let (before, child) = ablate_over_an_earlier_run(&dir);
        child.signal(signal);
        let o = child.wait(Duration::from_secs(30));
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(code), "{name}: {err}");
        assert_eq!(err.lines().count(), 1, "{name}: {err}");
        assert!(
            err.starts_with(&format!(
                "error: interrupted by {name}; nothing was written"
            )),
            "{err}"
        );
        assert!(snapshot(&dir) == before, "{name}: {:?}", names(&dir));
    }
}

#[test]
fn a_killed_run_leaves_only_a_staging_directory_that_the_next_run_removes() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let (before, child) = ablate_over_an_earlier_run(&dir);
    let pid = child.pid();
    child.signal(libc::SIGKILL);
    let _ = child.wait(Duration::from_secs(30));
    // SIGKILL cannot be handled: the published files are untouched, the staging directory
    // and the lock file (no longer locked) are all that is left.
    let after = snapshot(&dir);
    for (name, bytes) in &before {
        assert_eq!(after.get(name), Some(bytes), "{name}");
    }
    let extra: Vec<_> = after.keys().filter(|k| !before.contains_key(*k)).collect();
    let prefix = format!(".swslam-{pid}/");
    assert!(
        extra
            .iter()
            .all(|k| k.starts_with(&prefix) || *k == ".swslam.lock"),
        "{extra:?}"
    );
    let o = swslam(
        &[
            "run",
            SEED,
            "--variant",
            "frontend_only",
            "--steps",
            "5",
            "--force",
            "--quiet",
            "--out",
        ]
        .into_iter()
        .chain([dir.to_str().unwrap()])
        .collect::<Vec<_>>(),
        LIMIT,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let mut expected: Vec<String> = before.into_keys().collect();
    expected.sort();
    assert_eq!(names(&dir), expected);
}

#[test]
fn a_second_run_into_the_same_directory_is_refused_naming_the_first() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let out = dir.to_str().unwrap();
    let first = spawn(&["ablate", SEED, "--steps", "3000", "--quiet", "--out", out]);
    wait_until(LIMIT, "the first run to start writing", || {
        being_written(&dir, "frontend_only.rrd", &[]).is_some()
    });
    let second = swslam(
        &[
            "run",
            SEED,
            "--variant",
            "frontend_only",
            "--steps",
            "5",
            "--force",
            "--quiet",
            "--out",
            out,
        ],
        LIMIT,
    );
    let err = stderr(&second);
    assert_eq!(second.status.code(), Some(2), "{err}");
    assert_eq!(
        err.trim_end(),
        format!(
            "error: {out} is being written by PID {}; wait for it to finish or choose another --out",
            first.pid()
        )
    );
    first.signal(libc::SIGTERM);
    let o = first.wait(Duration::from_secs(30));
    assert_eq!(o.status.code(), Some(143), "{}", stderr(&o));
    // The first run created the directory: it is gone again.
    assert!(!dir.exists(), "{:?}", names(&dir));
}

/// A TCP listener on 127.0.0.1 that accepts every connection and holds it without reading.
/// With `settings`, it first sends an HTTP/2 SETTINGS frame, as a gRPC server does, so that
/// swslam takes it for a viewer. Returns the `--connect` URL.
fn hanging_viewer(settings: bool) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    std::thread::spawn(move || {
        let mut held = Vec::new();
        for mut stream in listener.incoming().flatten() {
            if settings {
                let _ = stream.write_all(&[0, 0, 0, 4, 0, 0, 0, 0, 0]);
            }
            held.push(stream);
        }
    });
    format!("rerun+http://127.0.0.1:{port}/proxy")
}

/// Runs `window_prior` over `steps` steps of the reference with `--connect url`; returns
/// the output and the recording.
fn run_connected(url: &str, dir: &Path, steps: &str) -> (Output, PathBuf) {
    let o = swslam(
        &[
            "run",
            SEED,
            "--variant",
            "window_prior",
            "--steps",
            steps,
            "--quiet",
            "--connect",
            url,
            "--out",
            dir.to_str().unwrap(),
        ],
        Duration::from_secs(90),
    );
    (o, dir.join("window_prior.rrd"))
}

#[test]
fn a_viewer_that_accepts_but_never_answers_costs_only_the_live_stream() {
    let tmp = tempfile::tempdir().unwrap();
    let url = hanging_viewer(false);
    let (o, rrd) = run_connected(&url, &tmp.path().join("out"), "30");
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains(&format!("warning: no Rerun viewer answers at {url}"))
            && err.contains("sent no HTTP/2 frame"),
        "{err}"
    );
    assert!(rrd::message_count(&rrd) > 10);
}

#[test]
fn a_viewer_that_stops_reading_costs_only_the_live_stream() {
    let tmp = tempfile::tempdir().unwrap();
    let url = hanging_viewer(true);
    // Enough steps (over a thousand messages) to fill every queue towards the viewer (ours
    // of 256 and the SDK's of 100) behind the 64 KiB its HTTP/2 flow control lets through.
    let (o, rrd) = run_connected(&url, &tmp.path().join("out"), "3000");
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert_eq!(
        err.lines().next().unwrap_or_default(),
        format!(
            "warning: the live stream to {url} stopped (the viewer took no data for 5 s); the recording file is still written in full"
        )
    );
    assert!(rrd::message_count(&rrd) > 10);
}

#[test]
fn a_viewer_that_goes_away_mid_run_costs_only_the_live_stream() {
    // Answers like a server, takes some data, then closes everything.
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    std::thread::spawn(move || {
        if let Ok((mut s, _)) = listener.accept() {
            let _ = s.write_all(&[0, 0, 0, 4, 0, 0, 0, 0, 0]);
            let _ = s.set_read_timeout(Some(Duration::from_secs(5)));
            let mut taken = 0;
            let mut buf = [0u8; 4096];
            while taken < 16 * 1024 {
                match s.read(&mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => taken += n,
                }
            }
        }
    });
    let tmp = tempfile::tempdir().unwrap();
    let url = format!("rerun+http://127.0.0.1:{port}/proxy");
    let (o, rrd) = run_connected(&url, &tmp.path().join("out"), "30");
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        err.starts_with(&format!("warning: the live stream to {url} stopped")),
        "{err}"
    );
    assert!(rrd::message_count(&rrd) > 10);
}

/// The official Rerun CLI, if installed (`scripts/install-viewer.sh`, or `SWSLAM_RERUN`).
fn rerun_cli() -> Option<PathBuf> {
    let path = std::env::var_os("SWSLAM_RERUN")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv-rerun/bin/rerun"));
    path.is_file().then_some(path)
}

#[test]
fn a_real_viewer_killed_mid_run_costs_only_the_live_stream() {
    let Some(rerun) = rerun_cli() else {
        let in_ci = std::env::var_os("CI").is_some_and(|v| !v.is_empty() && v != "false");
        assert!(
            !in_ci,
            "no Rerun CLI: CI installs it with scripts/install-viewer.sh"
        );
        eprintln!(
            "skipping a_real_viewer_killed_mid_run_costs_only_the_live_stream: no Rerun CLI \
             (scripts/install-viewer.sh installs one; or set SWSLAM_RERUN)"
        );
        return;
    };
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    // In a process group of its own: the pip-installed `rerun` is a Python script that runs
    // the viewer binary as its child, and killing the script alone would leave the viewer
    // serving (and running after the test).
    let mut server = Command::new(&rerun)
        .args([
            "--serve-grpc",
            "--bind",
            "127.0.0.1",
            "--port",
            &port.to_string(),
        ])
        .env("RERUN_ANALYTICS", "0")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .process_group(0)
        .spawn()
        .unwrap();
    wait_until(Duration::from_secs(60), "the viewer to listen", || {
        std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
    });
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("out");
    let url = format!("rerun+http://127.0.0.1:{port}/proxy");
    let child = spawn(&[
        "run",
        "experiments/long_run.toml",
        "--variant",
        "window_prior",
        "--steps",
        "3000",
        "--quiet",
        "--connect",
        &url,
        "--out",
        dir.to_str().unwrap(),
    ]);
    // Killed once the run is well under way.
    wait_until(LIMIT, "the run to write 2 MB", || {
        being_written(&dir, "window_prior.rrd", &[])
            .and_then(|f| std::fs::metadata(f).ok())
            .is_some_and(|m| m.len() > 2 << 20)
    });
    let group = libc::pid_t::try_from(server.id()).unwrap();
    assert_eq!(unsafe { libc::kill(-group, libc::SIGKILL) }, 0);
    server.wait().unwrap();
    let o = child.wait(Duration::from_secs(600));
    assert!(o.status.success(), "{}", stderr(&o));
    let rrd = dir.join("window_prior.rrd");
    let verify = Command::new(&rerun)
        .args(["rrd", "verify"])
        .arg(&rrd)
        .env("RERUN_ANALYTICS", "0")
        .output()
        .unwrap();
    assert!(
        verify.status.success(),
        "{}",
        String::from_utf8_lossy(&verify.stderr)
    );
}
