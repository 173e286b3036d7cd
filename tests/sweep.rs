//! Sweeps end to end: `--set` validated like the file, every backend and shard split giving
//! identical `sweep.csv` files with one build, a point equal to `montecarlo`, resuming, refusing
//! missing shards, the Slurm script, and `sweep.rrd` plotting against each swept key.

#[path = "common/rrd.rs"]
mod rrd;

use rerun::external::arrow::array::{Array as _, AsArray as _};
use rerun::external::arrow::datatypes::Float64Type;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The reference experiment with one RPE pair per run (steps 0 and 19 of 20):
/// `metrics::relative_pose_rmse` sums its pairs in hash-map order, which changes the last
/// bit between processes; one pair has no order.
fn experiment(dir: &Path) -> PathBuf {
    let path = dir.join("seed.toml");
    let text = format!(
        "{}\n[metrics]\nrpe_delta = 19\n",
        include_str!("../experiments/seed.toml")
    );
    std::fs::write(&path, text).unwrap();
    path
}

fn swslam(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_swslam"))
        .args(args)
        .output()
        .unwrap()
}

fn ok(args: &[&str]) -> Output {
    let o = swslam(args);
    assert!(
        o.status.success(),
        "swslam {args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The variants of experiments/seed.toml's run list.
const VARIANTS: usize = 5;

const GRID: [&str; 4] = [
    "--set",
    "backend.window=5,10",
    "--set",
    "sensor.noise_sigma=0.03,0.05",
];

/// `swslam sweep EXP --steps 20 GRID --runs 5 --out OUT` plus `extra`.
fn sweep(exp: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "sweep",
        exp.to_str().unwrap(),
        "--steps",
        "20",
        "--runs",
        "5",
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ];
    args.extend(GRID);
    args.extend(extra);
    swslam(&args)
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Rows of a CSV as maps from column to cell.
fn rows(csv: &str) -> Vec<BTreeMap<String, String>> {
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    lines
        .map(|l| {
            header
                .iter()
                .zip(l.split(','))
                .map(|(h, c)| (h.to_string(), c.to_string()))
                .collect()
        })
        .collect()
}

#[test]
fn set_errors_exit_2_naming_the_key_and_leave_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let exp = experiment(dir.path());
    for (set, named) in [
        ("backend.windwo=3,4", "backend.windwo"),
        ("backend.window=10,1", "backend.window"),
        ("sensor.range=3.0,far", "sensor.range"),
        ("sensor.range=0.05", "sensor.min_range"),
        ("motion.control[5]=0.1", "motion.control[5]"),
    ] {
        let out = dir.path().join("out");
        let o = swslam(&[
            "sweep",
            exp.to_str().unwrap(),
            "--set",
            set,
            "--runs",
            "2",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_eq!(o.status.code(), Some(2), "{set}: {}", stderr(&o));
        let err = stderr(&o);
        assert!(err.contains(&format!("`{named}`")), "{set}: {err}");
        assert_eq!(err.lines().count(), 1, "{set}: one line: {err}");
        assert!(!out.exists(), "{set} left {} behind", out.display());
    }
}

/// Runs every line of `jobs.txt` with the shell, last line first.
fn run_jobs_backwards(jobs: &Path) {
    for line in read(jobs).lines().rev() {
        let o = Command::new("sh").arg("-c").arg(line).output().unwrap();
        assert!(o.status.success(), "{line}: {}", stderr(&o));
    }
}

#[test]
fn backends_shard_orders_and_splits_merge_to_identical_files() {
    let dir = tempfile::tempdir().unwrap();
    let exp = experiment(dir.path());
    // Here, two shards at once, seeds cut 2 + 2 + 1.
    let local = dir.path().join("local");
    ok_out(sweep(
        &exp,
        &local,
        &["--local", "--jobs", "2", "--shard-runs", "2"],
    ));
    ok(&["merge", local.to_str().unwrap()]);
    // Emitted for GNU parallel, seeds cut 3 + 2, shards run last to first.
    let emitted = dir.path().join("emitted");
    ok_out(sweep(
        &exp,
        &emitted,
        &["--emit", "parallel", "--shard-runs", "3"],
    ));
    let jobs = emitted.join("jobs.txt");
    assert_eq!(read(&jobs).lines().count(), 4 * 2);
    run_jobs_backwards(&jobs);
    ok(&["merge", emitted.to_str().unwrap()]);

    let (a, b) = (
        read(&local.join("sweep.csv")),
        read(&emitted.join("sweep.csv")),
    );
    assert_eq!(a, b, "the merged results differ");
    let rows = rows(&a);
    assert_eq!(rows.len(), 4 * VARIANTS, "4 points × {VARIANTS} variants");
    assert!(rows.iter().all(|r| r["runs"] == "5"));
    // The first key varies slowest; the values are in their columns.
    let points: Vec<(&str, &str)> = rows
        .iter()
        .step_by(VARIANTS)
        .map(|r| {
            (
                r["backend.window"].as_str(),
                r["sensor.noise_sigma"].as_str(),
            )
        })
        .collect();
    assert_eq!(
        points,
        [("5", "0.03"), ("5", "0.05"), ("10", "0.03"), ("10", "0.05")]
    );
    // Timings depend on the machine: not in the merged table.
    assert!(!a.lines().next().unwrap().contains("_ms_"), "{a}");
    // The swept keys matter: the window changes window_prior's error, the noise every
    // variant's.
    let rmse = |w: &str, n: &str, v: &str| {
        rows.iter()
            .find(|r| r["backend.window"] == w && r["sensor.noise_sigma"] == n && r["variant"] == v)
            .map(|r| r["online_position_rmse_mean"].clone())
            .unwrap()
    };
    assert_ne!(
        rmse("5", "0.05", "window_prior"),
        rmse("10", "0.05", "window_prior")
    );
    assert_ne!(
        rmse("5", "0.03", "full_batch"),
        rmse("5", "0.05", "full_batch")
    );
}

fn ok_out(o: Output) -> Output {
    assert!(o.status.success(), "{}", stderr(&o));
    o
}

#[test]
fn a_grid_point_equals_montecarlo_on_its_configuration() {
    let dir = tempfile::tempdir().unwrap();
    let exp = experiment(dir.path());
    let mc = dir.path().join("mc");
    let e = exp.to_str().unwrap();
    ok(&[
        "montecarlo",
        e,
        "--runs",
        "5",
        "--seed",
        "4",
        "--steps",
        "20",
        "--out",
        mc.to_str().unwrap(),
        "--quiet",
    ]);
    let sw = dir.path().join("sweep");
    // 0.05 is the file's own noise: that point is the montecarlo configuration.
    ok(&[
        "sweep",
        e,
        "--set",
        "sensor.noise_sigma=0.02,0.05",
        "--runs",
        "5",
        "--seed",
        "4",
        "--steps",
        "20",
        "--shard-runs",
        "2",
        "--out",
        sw.to_str().unwrap(),
        "--local",
        "--quiet",
    ]);
    ok(&["merge", sw.to_str().unwrap()]);
    let reference = rows(&read(&mc.join("montecarlo_summary.csv")));
    let merged: Vec<_> = rows(&read(&sw.join("sweep.csv")))
        .into_iter()
        .filter(|r| r["sensor.noise_sigma"] == "0.05")
        .collect();
    assert_eq!(merged.len(), reference.len());
    let fixed = |cell: &str, digits: usize| format!("{:.digits$}", cell.parse::<f64>().unwrap());
    for (m, r) in merged.iter().zip(&reference) {
        assert_eq!(m["variant"], r["variant"]);
        assert_eq!(m["runs"], r["runs"]);
        for (mine, theirs, digits) in [
            ("online_position_rmse_mean", "online_position_rmse_mean", 6),
            ("online_position_rmse_std", "online_position_rmse_std", 6),
            ("online_heading_rmse_mean", "online_heading_rmse_mean", 6),
            ("final_position_rmse_mean", "final_trajectory_rmse_mean", 6),
            ("final_position_rmse_std", "final_trajectory_rmse_std", 6),
            ("rpe_position_rmse_mean", "rpe_position_rmse_mean", 6),
            ("pose_anees", "pose_anees", 4),
            ("pose_anees_lower", "pose_anees_lower", 4),
            ("pose_anees_upper", "pose_anees_upper", 4),
            ("landmark_anees", "landmark_anees", 4),
            ("landmark_anees_upper", "landmark_anees_upper", 4),
        ] {
            let got = m[mine].as_str();
            let expected = &r[theirs];
            if expected.is_empty() {
                assert_eq!(got, "", "{} {mine}: undefined in both", r["variant"]);
            } else {
                assert_eq!(&fixed(got, digits), expected, "{} {mine}", r["variant"]);
            }
        }
        assert_eq!(m["pose_anees_inside"], r["pose_anees_inside"]);
        assert_eq!(m["landmark_anees_inside"], r["landmark_anees_inside"]);
    }
}

#[test]
fn merge_names_missing_shards_and_partial_merges_what_is_there() {
    let dir = tempfile::tempdir().unwrap();
    let exp = experiment(dir.path());
    let out = dir.path().join("s");
    let o = out.to_str().unwrap();
    // 4 points × (3 + 2 seeds) = 8 shards; run shards 0, 1 (point 0 whole) and 2 (half of
    // point 1).
    ok_out(sweep(
        &exp,
        &out,
        &["--emit", "parallel", "--shard-runs", "3"],
    ));
    for id in ["0", "1", "2"] {
        ok(&["shard", o, id]);
    }
    // A killed job's leftovers are not a shard.
    std::fs::create_dir(out.join("shards/.3.partial-1-0")).unwrap();
    std::fs::write(out.join("shards/.3.partial-1-0/runs.csv"), "variant,seed\n").unwrap();

    let refused = swslam(&["merge", o]);
    assert_eq!(refused.status.code(), Some(2));
    let err = stderr(&refused);
    assert!(err.contains("5 of 8 shards are not complete: 3-7"), "{err}");
    assert!(err.contains("--partial"), "{err}");
    assert!(!out.join("sweep.csv").exists());

    ok(&["merge", o, "--partial"]);
    let merged = rows(&read(&out.join("sweep.csv")));
    let runs: Vec<(&str, &str)> = merged
        .iter()
        .map(|r| (r["point"].as_str(), r["runs"].as_str()))
        .collect();
    assert_eq!(
        runs,
        [("0", "5"); VARIANTS]
            .into_iter()
            .chain([("1", "3"); VARIANTS])
            .collect::<Vec<_>>()
    );
    // The bounds are those of the runs merged.
    assert_ne!(
        merged[0]["pose_anees_upper"],
        merged[VARIANTS]["pose_anees_upper"]
    );
}

#[test]
fn rerunning_resumes_and_a_different_plan_needs_force() {
    let dir = tempfile::tempdir().unwrap();
    let exp = experiment(dir.path());
    let out = dir.path().join("s");
    let o = out.to_str().unwrap();
    ok_out(sweep(&exp, &out, &["--shard-runs", "5"]));
    ok(&["shard", o, "2"]);
    let runs = out.join("shards/2/runs.csv");
    let before = (
        read(&runs),
        std::fs::metadata(&runs).unwrap().modified().unwrap(),
    );
    // Complete: skipped, untouched.
    let again = ok(&["shard", o, "2"]);
    assert!(
        stderr(&again).contains("already complete"),
        "{}",
        stderr(&again)
    );
    assert_eq!(
        before,
        (
            read(&runs),
            std::fs::metadata(&runs).unwrap().modified().unwrap()
        )
    );
    // The same sweep again resumes: only the other three run.
    let resumed = ok_out(sweep(&exp, &out, &["--shard-runs", "5", "--local"]));
    assert!(
        stderr(&resumed).contains("3 shards ran, 1 were complete already"),
        "{}",
        stderr(&resumed)
    );
    // A shard whose receipt is not this plan's is run again.
    let receipt = out.join("shards/1/shard.toml");
    let text = read(&receipt).replacen("fingerprint = \"", "fingerprint = \"0", 1);
    std::fs::write(&receipt, text).unwrap();
    let rerun = ok(&["shard", o, "1"]);
    assert!(stderr(&rerun).contains(": done:"), "{}", stderr(&rerun));
    // Another sweep in the same directory is refused, then replaces it with --force.
    let other = swslam(&[
        "sweep",
        exp.to_str().unwrap(),
        "--set",
        "backend.window=7",
        "--runs",
        "2",
        "--out",
        o,
    ]);
    assert_eq!(other.status.code(), Some(2));
    assert!(
        stderr(&other).contains("holds a different sweep"),
        "{}",
        stderr(&other)
    );
    let forced = swslam(&[
        "sweep",
        exp.to_str().unwrap(),
        "--set",
        "backend.window=7",
        "--runs",
        "2",
        "--out",
        o,
        "--force",
    ]);
    assert!(forced.status.success(), "{}", stderr(&forced));
    // Old shards do not count for the new plan.
    let merged = swslam(&["merge", o]);
    assert_eq!(merged.status.code(), Some(2));
    assert!(
        stderr(&merged).contains("no shard of the sweep"),
        "{}",
        stderr(&merged)
    );
    // No such shard.
    let none = swslam(&["shard", o, "99"]);
    assert_eq!(none.status.code(), Some(2));
    assert!(
        stderr(&none).contains("its shards are 0 to 0"),
        "{}",
        stderr(&none)
    );
}

#[test]
fn slurm_gets_an_array_job_with_one_task_per_shard() {
    let dir = tempfile::tempdir().unwrap();
    let exp = experiment(dir.path());
    let out = dir.path().join("s");
    ok_out(sweep(
        &exp,
        &out,
        &[
            "--emit",
            "slurm",
            "--shard-runs",
            "2",
            "--partition",
            "short",
            "--time",
            "0:30:00",
            "--mem",
            "1G",
            "--max-running",
            "3",
            "--cpus-per-task",
            "2",
        ],
    ));
    let script = read(&out.join("sweep.sbatch"));
    let dir_abs = std::fs::canonicalize(&out).unwrap();
    for line in [
        "#SBATCH --array=0-11%3".to_string(),
        "#SBATCH --partition=short".into(),
        "#SBATCH --time=0:30:00".into(),
        "#SBATCH --mem=1G".into(),
        "#SBATCH --cpus-per-task=2".into(),
        format!("#SBATCH --output={}/slurm/%A_%a.out", dir_abs.display()),
    ] {
        assert!(
            script.lines().any(|l| l == line),
            "no `{line}` in\n{script}"
        );
    }
    let exec = script.lines().last().unwrap();
    assert!(
        exec.contains(&format!(
            " shard {} \"$SLURM_ARRAY_TASK_ID\" --jobs \"${{SLURM_CPUS_PER_TASK:-1}}\"",
            dir_abs.display()
        )),
        "{exec}"
    );
    assert!(out.join("slurm").is_dir(), "sbatch needs the log directory");
    let syntax = Command::new("bash")
        .arg("-n")
        .arg(out.join("sweep.sbatch"))
        .output()
        .unwrap();
    assert!(syntax.status.success(), "{}", stderr(&syntax));

    for bad in [
        vec!["--emit", "slurm", "--time", "1 hour"],
        vec!["--emit", "slurm", "--mem", "lots"],
        vec!["--emit", "parallel", "--partition", "short"],
    ] {
        let o = sweep(&exp, &dir.path().join("bad"), &bad);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {}", stderr(&o));
    }
}

/// An entity's timelines and the (position, value) of its scalars.
type Series = (BTreeSet<String>, Vec<(i64, f64)>);

/// Every entity of a recording that holds scalars.
fn scalars(path: &Path) -> BTreeMap<String, Series> {
    let mut out: BTreeMap<String, Series> = BTreeMap::new();
    for chunk in rrd::recording_chunks(path) {
        if chunk.is_static() {
            continue;
        }
        let Some(column) = chunk.components().get_array("Scalars:scalars".into()) else {
            continue;
        };
        let entry = out.entry(chunk.entity_path().to_string()).or_default();
        entry
            .0
            .extend(chunk.timelines().keys().map(|t| t.to_string()));
        let Some(times) = chunk.timelines().values().next() else {
            continue;
        };
        let values: Vec<f64> = (0..column.len())
            .map(|row| column.value(row).as_primitive::<Float64Type>().value(0))
            .collect();
        for (t, v) in times.times_raw().iter().zip(values) {
            entry.1.push((*t, v));
        }
    }
    out
}

#[test]
fn sweep_rrd_plots_every_metric_against_each_key() {
    let dir = tempfile::tempdir().unwrap();
    let exp = experiment(dir.path());
    let out = dir.path().join("s");
    ok_out(sweep(&exp, &out, &["--local", "--shard-runs", "5"]));
    ok(&["merge", out.to_str().unwrap()]);
    let csv = rows(&read(&out.join("sweep.csv")));
    let entities = scalars(&out.join("sweep.rrd"));
    let mean = |w: &str, n: &str, v: &str, metric: &str| -> f64 {
        csv.iter()
            .find(|r| r["backend.window"] == w && r["sensor.noise_sigma"] == n && r["variant"] == v)
            .map(|r| r[metric].parse().unwrap())
            .unwrap()
    };
    // Against the window: one series per variant and noise level, on the window's timeline.
    let e = &entities[r"/backend.window/online_position_rmse/window_prior/sensor.noise_sigma\=0.05/mean"];
    assert_eq!(e.0, BTreeSet::from(["backend.window".to_string()]));
    assert_eq!(
        e.1,
        [
            (
                5,
                mean("5", "0.05", "window_prior", "online_position_rmse_mean")
            ),
            (
                10,
                mean("10", "0.05", "window_prior", "online_position_rmse_mean")
            ),
        ]
    );
    // Against the noise: decimals scaled onto their own timeline.
    let e = &entities[r"/sensor.noise_sigma/pose_anees/full_batch/backend.window\=10/anees"];
    assert_eq!(
        e.0,
        BTreeSet::from(["sensor.noise_sigma × 100".to_string()])
    );
    assert_eq!(
        e.1,
        [
            (3, mean("10", "0.03", "full_batch", "pose_anees")),
            (5, mean("10", "0.05", "full_batch", "pose_anees")),
        ]
    );
    // Every metric of the table is plotted against every key, with the ANEES bounds.
    let metrics: Vec<String> = csv[0]
        .keys()
        .filter_map(|k| k.strip_suffix("_mean").map(String::from))
        .collect();
    assert!(metrics.len() >= 10, "{metrics:?}");
    for key in ["backend.window", "sensor.noise_sigma"] {
        for m in &metrics {
            assert!(
                entities
                    .keys()
                    .any(|e| e.starts_with(&format!("/{key}/{m}/"))),
                "no /{key}/{m}"
            );
        }
        let upper = &entities[&format!("/{key}/pose_anees/bounds/upper")];
        assert_eq!(upper.1.len(), 2);
        assert!(upper
            .1
            .iter()
            .all(|&(_, v)| v.to_bits()
                == csv[0]["pose_anees_upper"].parse::<f64>().unwrap().to_bits()));
    }
}
