//! A set of outputs published together or not at all.
//!
//! A command that writes into an output directory `DIR` (`run`, `ablate`, `montecarlo`,
//! `export`) opens an [`OutputSet`] naming every file it will write. The set locks `DIR`
//! (see [`DirLock`]), writes each file complete into the staging directory
//! `DIR/.swslam-PID/` and, when every one is written and verified, renames them into
//! `DIR` ([`OutputSet::publish`]). A failure at any point before that, a full disk, an
//! error, a signal, removes the staging directory: `DIR` is left as it was.
//!
//! Why per-file renames and not a directory swapped in whole: the staging directory lives
//! inside `DIR`, so it is always on the same filesystem even when `DIR` is a mount point,
//! and files of `DIR` that the set does not write (an earlier run's other variants, a
//! user's notes, subdirectories) stay where they are, untouched; a swap would have to
//! carry them over, and cannot replace a mount point at all. The renames are made
//! all-or-nothing by three rules:
//!
//! - signals wait while they run ([`interrupt::publish`]);
//! - a rename that fails undoes the ones before it (each replaced file was moved aside into
//!   the staging directory first, so it can be moved back);
//! - before the first rename, a journal (`PUBLISH`, the names) is written and synced in the
//!   staging directory. Only a process killed outright (SIGKILL, power loss) during the
//!   renames leaves a journal behind; the next run that opens `DIR` finds it, under the
//!   lock, and completes those renames before anything else, so `DIR` again holds one
//!   whole set. A staging directory without a journal is what a killed run leaves
//!   mid-run: it is removed.

use super::interrupt::{self, Registration, Temporary};
use super::lock::DirLock;
use crate::error::{Error, Result};
use std::io::Write as _;
use std::path::{Path, PathBuf};

/// Prefix of staging directories inside an output directory.
const STAGING_PREFIX: &str = ".swslam-";
/// The journal of a publish in progress, inside the staging directory.
const JOURNAL: &str = "PUBLISH";
/// Where replaced files wait, inside the staging directory, until the publish is done.
const REPLACED: &str = "replaced";

/// Files being written into a directory, published together by [`OutputSet::publish`] or
/// not at all (on drop).
#[derive(Debug)]
pub struct OutputSet {
    dir: PathBuf,
    staging: PathBuf,
    names: Vec<String>,
    /// Directories this set created (parents first), removed again if left empty.
    created: Vec<PathBuf>,
    registration: Registration,
    lock: Option<DirLock>,
}

impl OutputSet {
    /// Claims `dir` for the files `names`: creates it if needed, locks it, completes or
    /// removes what killed runs left, refuses existing files unless `force`, and creates
    /// the staging directory.
    pub fn create(dir: &Path, names: &[String], force: bool) -> Result<Self> {
        let created = create_dirs(dir)?;
        let registration = interrupt::register(
            dir.display().to_string(),
            created
                .iter()
                .map(|d| Temporary::EmptyDir(d.clone()))
                .collect(),
        );
        let mut set = Self {
            dir: dir.to_path_buf(),
            staging: dir.join(format!("{STAGING_PREFIX}{}", std::process::id())),
            names: names.to_vec(),
            created,
            registration,
            lock: None,
        };
        let lock = DirLock::acquire(dir)?;
        interrupt::add(
            &set.registration,
            Temporary::File(lock.path().to_path_buf()),
        );
        set.lock = Some(lock);
        recover(dir)?;
        let existing: Vec<PathBuf> = names.iter().map(|n| dir.join(n)).collect();
        super::check_free(&existing, force)?;
        // Registered before it exists, so that a signal during its creation removes it too.
        interrupt::add(&set.registration, Temporary::Tree(set.staging.clone()));
        std::fs::create_dir(&set.staging).map_err(|source| Error::Write {
            path: dir.to_path_buf(),
            source,
        })?;
        Ok(set)
    }

    /// Where to write the output `name` until it is published.
    pub fn staged(&self, name: &str) -> PathBuf {
        self.staging.join(name)
    }

    /// The final path of the output `name`, for messages.
    pub fn destination(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// Writes the output `name` whole and syncs it to disk.
    pub fn write(&self, name: &str, bytes: &[u8]) -> Result<()> {
        std::fs::File::create(self.staged(name))
            .and_then(|mut f| f.write_all(bytes).and_then(|()| f.sync_all()))
            .map_err(|source| Error::Write {
                path: self.destination(name),
                source,
            })
    }

    /// Renames every output into the directory, all or none (see the module
    /// documentation), and returns their final paths.
    pub fn publish(mut self) -> Result<Vec<PathBuf>> {
        for name in &self.names {
            if !self.staged(name).is_file() {
                return Err(Error::Write {
                    path: self.destination(name),
                    source: std::io::Error::other("the output was never written"),
                });
            }
        }
        // On failure, the registration still covers the temporary paths until `self`'s drop
        // removes them.
        interrupt::publish(&self.registration, || self.rename_all())?;
        self.created.clear();
        Ok(self.names.iter().map(|n| self.dir.join(n)).collect())
    }

    /// The renames of [`OutputSet::publish`], undone on failure.
    fn rename_all(&self) -> Result<()> {
        let fail = |path: &Path| {
            let path = path.to_path_buf();
            move |source| Error::Write { path, source }
        };
        let mut journal = self.names.join("\n");
        journal.push('\n');
        std::fs::File::create(self.staging.join(JOURNAL))
            .and_then(|mut f| f.write_all(journal.as_bytes()).and_then(|()| f.sync_all()))
            .and_then(|()| sync_dir(&self.staging))
            .map_err(fail(&self.dir))?;
        let replaced = self.staging.join(REPLACED);
        std::fs::create_dir_all(&replaced).map_err(fail(&self.dir))?;
        // For each output done: whether it replaced an existing file.
        let mut done: Vec<(&str, bool)> = Vec::new();
        let mut result = Ok(());
        for name in &self.names {
            let dest = self.dir.join(name);
            let replacing = dest.symlink_metadata().is_ok();
            let step = (|| {
                if replacing {
                    std::fs::rename(&dest, replaced.join(name))?;
                }
                std::fs::rename(self.staged(name), &dest)
            })();
            match step {
                Ok(()) => done.push((name, replacing)),
                Err(source) => {
                    // A replaced file moved aside but the new one not in place: move it back.
                    if replacing && !dest.exists() {
                        let _ = std::fs::rename(replaced.join(name), &dest);
                    }
                    result = Err(Error::Write { path: dest, source });
                    break;
                }
            }
        }
        if result.is_err() {
            for (name, replacing) in done.into_iter().rev() {
                let dest = self.dir.join(name);
                let _ = std::fs::rename(&dest, self.staged(name));
                if replacing {
                    let _ = std::fs::rename(replaced.join(name), &dest);
                }
            }
            let _ = std::fs::remove_file(self.staging.join(JOURNAL));
            return result;
        }
        sync_dir(&self.dir).map_err(fail(&self.dir))?;
        // Published: the journal and what the outputs replaced are no longer needed.
        let _ = std::fs::remove_dir_all(&self.staging);
        Ok(())
    }
}

impl Drop for OutputSet {
    /// An unpublished set leaves the directory as it was: the staging directory goes, the
    /// lock is released (and its file removed), and directories the set created go again
    /// if nothing else is in them.
    fn drop(&mut self) {
        interrupt::quietly(|| {
            let _ = std::fs::remove_dir_all(&self.staging);
            self.lock = None;
            for d in self.created.iter().rev() {
                let _ = std::fs::remove_dir(d);
            }
        });
    }
}

/// Creates `dir` and its missing parents; returns those it created, parents first.
fn create_dirs(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut missing = Vec::new();
    let mut d = Some(dir);
    while let Some(p) = d {
        if p.as_os_str().is_empty() || p.exists() {
            break;
        }
        missing.push(p.to_path_buf());
        d = p.parent();
    }
    missing.reverse();
    let mut created = Vec::new();
    for p in missing {
        match std::fs::create_dir(&p) {
            Ok(()) => created.push(p),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && p.is_dir() => {}
            Err(source) => {
                for c in created.iter().rev() {
                    let _ = std::fs::remove_dir(c);
                }
                return Err(Error::Write { path: p, source });
            }
        }
    }
    Ok(created)
}

/// Completes the publish of a killed run (a staging directory with a journal) and removes
/// every staging directory left in `dir`. Called with the lock held, so no live run owns
/// any of them.
fn recover(dir: &Path) -> Result<()> {
    let entries = std::fs::read_dir(dir).map_err(|source| Error::Read {
        path: dir.to_path_buf(),
        source,
    })?;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let path = entry.path();
        if !name.starts_with(STAGING_PREFIX) || !path.is_dir() {
            continue;
        }
        if let Ok(journal) = std::fs::read_to_string(path.join(JOURNAL)) {
            let mut completed = 0;
            for out in journal.lines().filter(|n| is_plain_name(n)) {
                let staged = path.join(out);
                if staged.is_file() {
                    std::fs::rename(&staged, dir.join(out)).map_err(|source| Error::Write {
                        path: dir.join(out),
                        source,
                    })?;
                    completed += 1;
                }
            }
            sync_dir(dir).map_err(|source| Error::Write {
                path: dir.to_path_buf(),
                source,
            })?;
            eprintln!(
                "note: {} held the outputs of a run killed while publishing them; moved the last {completed} into place",
                path.display()
            );
        }
        std::fs::remove_dir_all(&path).map_err(|source| Error::Write { path, source })?;
    }
    Ok(())
}

/// A file name without directories (what a journal may name).
fn is_plain_name(name: &str) -> bool {
    !name.is_empty() && name != "." && name != ".." && !name.contains('/')
}

/// Makes the renames and creations in `dir` durable.
fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(n: &[&str]) -> Vec<String> {
        n.iter().map(|s| s.to_string()).collect()
    }

    fn listing(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn a_published_set_replaces_its_files_and_leaves_the_others() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("out");
        std::fs::create_dir(&dir).unwrap();
        std::fs::write(dir.join("a.csv"), "old a").unwrap();
        std::fs::write(dir.join("notes.txt"), "mine").unwrap();
        let set = OutputSet::create(&dir, &names(&["a.csv", "b.rrd"]), true).unwrap();
        set.write("a.csv", b"new a").unwrap();
        set.write("b.rrd", b"new b").unwrap();
        // Nothing is visible before the publish.
        assert_eq!(std::fs::read_to_string(dir.join("a.csv")).unwrap(), "old a");
        assert!(!dir.join("b.rrd").exists());
        let paths = set.publish().unwrap();
        assert_eq!(paths, [dir.join("a.csv"), dir.join("b.rrd")]);
        assert_eq!(std::fs::read_to_string(dir.join("a.csv")).unwrap(), "new a");
        assert_eq!(listing(&dir), ["a.csv", "b.rrd", "notes.txt"]);
    }

    #[test]
    fn an_unpublished_set_leaves_the_directory_as_it_was() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("new/out");
        let set = OutputSet::create(&dir, &names(&["a.csv"]), false).unwrap();
        set.write("a.csv", b"x").unwrap();
        drop(set);
        // Both directories it created are gone again.
        assert_eq!(listing(tmp.path()), Vec::<String>::new());

        let kept = tmp.path().join("kept");
        std::fs::create_dir(&kept).unwrap();
        std::fs::write(kept.join("a.csv"), "old").unwrap();
        let set = OutputSet::create(&kept, &names(&["a.csv"]), true).unwrap();
        set.write("a.csv", b"new").unwrap();
        drop(set);
        assert_eq!(listing(&kept), ["a.csv"]);
        assert_eq!(std::fs::read_to_string(kept.join("a.csv")).unwrap(), "old");
    }

    #[test]
    fn existing_outputs_need_force_and_an_unwritten_output_fails_the_publish() {
        let tmp = tempfile::tempdir().unwrap();
        std::fs::write(tmp.path().join("a.csv"), "old").unwrap();
        match OutputSet::create(tmp.path(), &names(&["a.csv"]), false) {
            Err(Error::OutputExists { path }) => assert_eq!(path, tmp.path().join("a.csv")),
            other => panic!("expected OutputExists, got {other:?}"),
        }
        let set = OutputSet::create(tmp.path(), &names(&["a.csv", "b.csv"]), true).unwrap();
        set.write("a.csv", b"new").unwrap();
        let err = set.publish().unwrap_err().to_string();
        assert!(
            err.contains("b.csv") && err.contains("never written"),
            "{err}"
        );
        assert_eq!(listing(tmp.path()), ["a.csv"]);
        assert_eq!(
            std::fs::read_to_string(tmp.path().join("a.csv")).unwrap(),
            "old"
        );
    }

    #[test]
    fn a_failed_rename_undoes_the_ones_before_it() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        std::fs::write(dir.join("a.csv"), "old a").unwrap();
        // `b.csv` is a non-empty directory: the rename of the new file onto it fails.
        std::fs::create_dir(dir.join("b.csv")).unwrap();
        std::fs::write(dir.join("b.csv/inside"), "").unwrap();
        let set = OutputSet::create(dir, &names(&["a.csv", "b.csv", "c.csv"]), true).unwrap();
        for n in ["a.csv", "b.csv", "c.csv"] {
            set.write(n, b"new").unwrap();
        }
        // Replacing `b.csv` first moves the directory aside; a non-empty directory where it
        // would go makes that rename fail, after `a.csv` was already replaced.
        std::fs::create_dir_all(set.staging.join(REPLACED).join("b.csv/x")).unwrap();
        assert!(set.publish().is_err());
        assert_eq!(listing(dir), ["a.csv", "b.csv"]);
        assert_eq!(std::fs::read_to_string(dir.join("a.csv")).unwrap(), "old a");
        assert!(dir.join("b.csv/inside").exists());
    }

    #[test]
    fn a_publish_killed_midway_is_completed_by_the_next_run_and_a_killed_run_is_removed() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        std::fs::write(dir.join("a.csv"), "new a").unwrap(); // already renamed
        std::fs::write(dir.join("b.csv"), "old b").unwrap(); // not yet replaced
        let killed = dir.join(".swslam-4194304");
        std::fs::create_dir(&killed).unwrap();
        std::fs::write(killed.join(JOURNAL), "a.csv\nb.csv\n../escape\n").unwrap();
        std::fs::write(killed.join("b.csv"), "new b").unwrap();
        // A run killed before publishing: its staging directory has no journal.
        let mid_run = dir.join(".swslam-4194305");
        std::fs::create_dir(&mid_run).unwrap();
        std::fs::write(mid_run.join("c.csv"), "partial").unwrap();

        let set = OutputSet::create(dir, &names(&["d.csv"]), false).unwrap();
        drop(set);
        assert_eq!(listing(dir), ["a.csv", "b.csv"]);
        assert_eq!(std::fs::read_to_string(dir.join("b.csv")).unwrap(), "new b");
    }
}
