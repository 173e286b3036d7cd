//! Embeds the git commit the binary is built from, for the `run.json` every run writes:
//! `SWSLAM_GIT_COMMIT` (the full hash of `HEAD`, or `unknown` outside a git checkout or
//! without git) and `SWSLAM_GIT_DIRTY` (`true` when tracked files differ from `HEAD` at
//! build time, `false`, or `unknown`). Never fails the build.

use std::path::Path;
use std::process::Command;

/// Runs `git ARGS` in the crate's directory; its trimmed stdout when it succeeds.
fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    // Rebuilt when the commit, the index or the sources change, so that neither value goes
    // stale (a directory is scanned whole).
    println!("cargo:rerun-if-changed=src");
    println!("cargo:rerun-if-changed=Cargo.toml");
    let mut watched = vec!["HEAD".to_string(), "index".into(), "packed-refs".into()];
    if let Some(head_ref) = git(&["symbolic-ref", "-q", "HEAD"]) {
        watched.push(head_ref);
    }
    for name in watched {
        if let Some(path) = git(&["rev-parse", "--git-path", &name]) {
            let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(path);
            if path.exists() {
                println!("cargo:rerun-if-changed={}", path.display());
            }
        }
    }
    let commit = git(&["rev-parse", "HEAD"])
        .filter(|c| !c.is_empty())
        .unwrap_or_else(|| "unknown".into());
    let dirty = match (
        commit.as_str(),
        git(&["status", "--porcelain", "--untracked-files=no"]),
    ) {
        ("unknown", _) | (_, None) => "unknown",
        (_, Some(s)) if s.is_empty() => "false",
        _ => "true",
    };
    println!("cargo:rustc-env=SWSLAM_GIT_COMMIT={commit}");
    println!("cargo:rustc-env=SWSLAM_GIT_DIRTY={dirty}");
}
