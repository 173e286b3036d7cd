//! Work for a scheduler: `jobs.txt` for GNU parallel and `sweep.sbatch`, a Slurm array job.
//! Both run `swslam shard DIR ID`, which skips a complete shard, so submitting again
//! resumes.

use super::plan::Plan;
use crate::error::{Error, Result};
use std::path::Path;

/// The GNU parallel job list's name in a sweep directory.
pub const JOBS_FILE: &str = "jobs.txt";
/// The Slurm script's name in a sweep directory.
pub const SBATCH_FILE: &str = "sweep.sbatch";
/// Slurm's default `MaxArraySize`: array indices up to 1000.
pub const SLURM_DEFAULT_MAX_ARRAY_SIZE: usize = 1001;

/// A word for the shell, single-quoted unless it is plainly safe.
pub fn shell_quote(s: &str) -> String {
    if !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || "/._-+=:,@%".contains(c))
    {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

/// `jobs.txt`: one `swslam shard DIR ID` a line, for
/// `parallel --joblog DIR/joblog --resume -a DIR/jobs.txt`.
pub fn jobs_txt(exe: &Path, dir: &Path, plan: &Plan) -> String {
    let (exe, dir) = (
        shell_quote(&exe.to_string_lossy()),
        shell_quote(&dir.to_string_lossy()),
    );
    plan.shards
        .iter()
        .map(|s| format!("{exe} shard {dir} {}\n", s.id))
        .collect()
}

/// Resources of the Slurm array job; `None` leaves a setting to the cluster's default.
#[derive(Debug, Clone, Default)]
pub struct Slurm {
    pub partition: Option<String>,
    pub time: Option<String>,
    pub mem: Option<String>,
    /// At most this many tasks at once (`%K`).
    pub max_running: Option<usize>,
    /// Cores per task; the shard runs its seeds on that many threads.
    pub cpus_per_task: usize,
}

/// Refuses a value that is not of the form Slurm takes, so that it cannot break the script.
fn check(flag: &str, value: &str, ok: impl Fn(char) -> bool, form: &str) -> Result<()> {
    if !value.is_empty() && value.chars().all(ok) {
        Ok(())
    } else {
        Err(Error::Usage(format!("{flag} {value:?}: expected {form}")))
    }
}

impl Slurm {
    /// Checks the settings' form (not whether the cluster has them: sbatch says that).
    pub fn validate(&self) -> Result<()> {
        if let Some(p) = &self.partition {
            check(
                "--partition",
                p,
                |c| c.is_ascii_alphanumeric() || "_.,-".contains(c),
                "a partition name (or several, comma-separated)",
            )?;
        }
        if let Some(t) = &self.time {
            check(
                "--time",
                t,
                |c| c.is_ascii_digit() || ":-".contains(c),
                "a Slurm time limit such as 30, 2:00:00 or 1-12:00:00",
            )?;
        }
        if let Some(m) = &self.mem {
            let digits = m.trim_end_matches(['K', 'M', 'G', 'T', 'k', 'm', 'g', 't']);
            check(
                "--mem",
                m,
                |c| c.is_ascii_alphanumeric(),
                "memory per task such as 2G or 500M",
            )?;
            if digits.is_empty()
                || !digits.chars().all(|c| c.is_ascii_digit())
                || m.len() - digits.len() > 1
            {
                return Err(Error::Usage(format!(
                    "--mem {m:?}: expected memory per task such as 2G or 500M"
                )));
            }
        }
        Ok(())
    }
}

/// `sweep.sbatch`: an array job whose task `i` runs shard `i`.
pub fn sbatch(exe: &Path, dir: &Path, plan: &Plan, slurm: &Slurm) -> Result<String> {
    slurm.validate()?;
    let dir_text = dir.to_string_lossy();
    // `#SBATCH` lines are not shell words: a path there cannot be quoted.
    if dir_text.contains(|c: char| c.is_whitespace() || "'\"\\$`".contains(c)) {
        return Err(Error::Usage(format!(
            "--emit slurm: the sweep directory {dir_text:?} holds a blank or a quote, which a \
             `#SBATCH --output` line cannot carry; choose another --out"
        )));
    }
    let last = plan.shards.len().saturating_sub(1);
    let mut array = format!("0-{last}");
    if let Some(k) = slurm.max_running {
        array += &format!("%{k}");
    }
    let mut s = String::from("#!/bin/bash\n");
    s += &format!(
        "# The sweep in {dir_text} as a Slurm array job: task i runs shard i, and a shard that is\n\
         # complete returns at once, so submitting again resumes.\n\
         #   sbatch {dir_text}/{SBATCH_FILE}                  every shard\n\
         #   sbatch --array=3,7-9 {dir_text}/{SBATCH_FILE}    only these (`swslam merge` names the missing ones)\n"
    );
    s += &format!("#SBATCH --job-name=swslam-{}\n", plan.name);
    s += &format!("#SBATCH --array={array}\n");
    s += &format!("#SBATCH --output={dir_text}/slurm/%A_%a.out\n");
    s += &format!("#SBATCH --cpus-per-task={}\n", slurm.cpus_per_task.max(1));
    for (flag, value) in [
        ("partition", &slurm.partition),
        ("time", &slurm.time),
        ("mem", &slurm.mem),
    ] {
        if let Some(v) = value {
            s += &format!("#SBATCH --{flag}={v}\n");
        }
    }
    s += "set -eu\n";
    s += &format!(
        "exec {} shard {} \"$SLURM_ARRAY_TASK_ID\" --jobs \"${{SLURM_CPUS_PER_TASK:-1}}\"\n",
        shell_quote(&exe.to_string_lossy()),
        shell_quote(&dir_text)
    );
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn words_are_quoted_for_the_shell_when_needed() {
        assert_eq!(
            shell_quote("/opt/swslam/bin/swslam"),
            "/opt/swslam/bin/swslam"
        );
        assert_eq!(shell_quote("/tmp/my sweep"), "'/tmp/my sweep'");
        assert_eq!(shell_quote("it's"), r"'it'\''s'");
        assert_eq!(shell_quote(""), "''");
    }

    #[test]
    fn slurm_settings_that_could_break_the_script_are_refused() {
        let ok = Slurm {
            partition: Some("short,long".into()),
            time: Some("1-02:00:00".into()),
            mem: Some("2G".into()),
            max_running: Some(4),
            cpus_per_task: 1,
        };
        assert!(ok.validate().is_ok());
        for bad in [
            Slurm {
                partition: Some("a b".into()),
                ..ok.clone()
            },
            Slurm {
                time: Some("1h\n#SBATCH --x".into()),
                ..ok.clone()
            },
            Slurm {
                mem: Some("2GB".into()),
                ..ok.clone()
            },
            Slurm {
                mem: Some("G".into()),
                ..ok.clone()
            },
        ] {
            let e = bad.validate().unwrap_err();
            assert!(e.is_input(), "{e}");
        }
    }
}
