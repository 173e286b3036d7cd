//! A recording written by `swslam run` decodes back with the rerun crate and holds every
//! entity of the recording contract with one row per step, or, with `--record-every K`,
//! one row per K steps and whole trajectories.

#[path = "common/rrd.rs"]
mod rrd;

use rerun::log::Chunk;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

const STEPS: usize = 30;

/// Entities logged once per recorded step (every step unless `--record-every`), for
/// `window_prior` from step 0 on.
const PER_STEP: [&str; 19] = [
    "/world/truth/pose",
    "/world/estimate/pose",
    "/world/window/poses",
    "/world/window/landmarks",
    "/world/window/pose_covariance",
    "/world/window/landmark_covariance",
    "/world/frontend/tracked",
    "/world/observations",
    "/metrics/residual/before",
    "/metrics/residual/after",
    "/metrics/residual/observation",
    "/metrics/residual/prior",
    "/metrics/cost",
    "/metrics/iterations",
    "/metrics/error/position",
    "/metrics/error/heading",
    "/metrics/window/poses",
    "/metrics/window/landmarks",
    "/metrics/time/step_ms",
];

#[derive(Default, Debug)]
struct EntityStats {
    rows: usize,
    /// The `step` of each row, in the order decoded.
    steps: Vec<i64>,
    static_chunks: usize,
}

/// Decoded recording: per entity, rows on the `step` timeline and static chunks; and the
/// numeric components by entity.
struct Decoded {
    entities: BTreeMap<String, EntityStats>,
    chunks: Vec<Chunk>,
    timelines: std::collections::BTreeSet<String>,
}

fn decode(path: &Path) -> Decoded {
    let mut entities: BTreeMap<String, EntityStats> = BTreeMap::new();
    let mut timelines = std::collections::BTreeSet::new();
    let step = rerun::TimelineName::from("step");
    let chunks = rrd::recording_chunks(path);
    for chunk in &chunks {
        let e = entities.entry(chunk.entity_path().to_string()).or_default();
        for name in chunk.timelines().keys() {
            timelines.insert(name.to_string());
        }
        if chunk.is_static() {
            e.static_chunks += 1;
        } else if let Some(tc) = chunk.timelines().get(&step) {
            e.rows += tc.num_rows();
            e.steps.extend_from_slice(tc.times_raw());
        }
    }
    Decoded {
        entities,
        chunks,
        timelines,
    }
}

fn run(out: &Path, variant: &str) -> std::path::PathBuf {
    run_with(out, variant, STEPS, &[])
}

/// `swslam run` of `variant` over `steps` steps with `extra` arguments; the recording's path.
fn run_with(out: &Path, variant: &str, steps: usize, extra: &[&str]) -> std::path::PathBuf {
    let status = Command::new(env!("CARGO_BIN_EXE_swslam"))
        .args([
            "run",
            "experiments/seed.toml",
            "--variant",
            variant,
            "--quiet",
            "--steps",
        ])
        .arg(steps.to_string())
        .arg("--out")
        .arg(out)
        .args(extra)
        .status()
        .unwrap();
    assert!(status.success());
    out.join(format!("{variant}.rrd"))
}

#[test]
fn recording_holds_every_entity_of_the_contract() {
    let dir = tempfile::tempdir().unwrap();
    let path = run(dir.path(), "window_prior");
    let d = decode(&path);

    // No wall-clock timeline: only `step` and `time`.
    assert_eq!(
        d.timelines.iter().map(String::as_str).collect::<Vec<_>>(),
        ["step", "time"]
    );

    for e in PER_STEP {
        let rows = d.entities.get(e).map_or(0, |s| s.rows);
        assert_eq!(rows, STEPS, "{e}: {rows} rows");
    }
    assert!(d.entities["/world/truth/landmarks"].static_chunks > 0);
    // Trajectories are logged in chunks below their entity: one row per step in total.
    for t in ["/world/truth/trajectory", "/world/estimate/trajectory"] {
        let rows: usize = d
            .entities
            .iter()
            .filter(|(k, _)| k.starts_with(&format!("{t}/")))
            .map(|(_, s)| s.rows)
            .sum();
        assert_eq!(rows, STEPS, "{t}");
    }
    // With W = 20 and 30 steps, 10 marginalisations are logged.
    assert_eq!(d.entities["/log"].rows, STEPS - 20);
    // Properties: the resolved config, variant and seed.
    assert!(d.entities.contains_key("/__properties/swslam"));
    // The configuration and the summary table, as static documents.
    for doc in ["/config", "/summary"] {
        assert!(d.entities[doc].static_chunks > 0, "{doc}");
    }

    // The latest pose's covariance is a readable 3×3, symmetric and positive.
    use rerun::external::arrow::array::{Array as _, AsArray as _};
    use rerun::external::arrow::datatypes::Float64Type;
    let mut covs = 0;
    for c in d
        .chunks
        .iter()
        .filter(|c| c.entity_path().to_string() == "/world/estimate/pose")
    {
        let list = c
            .components()
            .get_array("covariance".into())
            .expect("covariance component");
        for row in 0..list.len() {
            let v = list.value(row);
            let v = v.as_primitive::<Float64Type>().values();
            assert_eq!(v.len(), 9);
            assert!(v[0] > 0.0 && v[4] > 0.0 && v[8] > 0.0);
            assert!((v[1] - v[3]).abs() < 1e-12 && (v[2] - v[6]).abs() < 1e-12);
            covs += 1;
        }
    }
    assert_eq!(covs, STEPS);
    // Window landmarks carry their IDs and 2×2 covariances.
    for (n, cov) in window_landmarks(&d) {
        assert!(n > 0);
        assert_eq!(cov.len(), 4 * n);
    }
}

/// Each row of `/world/window/landmarks`: how many landmarks, and their covariance entries.
fn window_landmarks(d: &Decoded) -> Vec<(usize, rerun::external::arrow::array::Float64Array)> {
    use rerun::external::arrow::array::{Array as _, AsArray as _};
    use rerun::external::arrow::datatypes::Float64Type;
    let mut rows = Vec::new();
    for c in d
        .chunks
        .iter()
        .filter(|c| c.entity_path().to_string() == "/world/window/landmarks")
    {
        let ids = c.components().get_array("ids".into()).unwrap();
        let cov = c.components().get_array("covariance".into()).unwrap();
        for row in 0..ids.len() {
            let v = cov.value(row);
            rows.push((
                ids.value(row).len(),
                v.as_primitive::<Float64Type>().clone(),
            ));
        }
    }
    rows
}

#[test]
fn frontend_only_recording_decodes() {
    let dir = tempfile::tempdir().unwrap();
    let d = decode(&run(dir.path(), "frontend_only"));
    assert_eq!(d.entities["/world/estimate/pose"].rows, STEPS);
    // The front-end solves from step 1 on.
    assert_eq!(d.entities["/metrics/residual/after"].rows, STEPS - 1);
    // It computes no landmark covariances: each window landmark's four entries are nulls,
    // not NaN (which would make two recordings of the same run compare unequal).
    use rerun::external::arrow::array::Array as _;
    let rows = window_landmarks(&d);
    assert!(rows.iter().any(|(n, _)| *n > 0));
    for (n, cov) in rows {
        assert_eq!(cov.len(), 4 * n);
        assert_eq!(cov.null_count(), 4 * n);
    }
}

/// Each trajectory chunk entity below `root` with the points of its latest row, by chunk.
fn latest_strips(d: &Decoded, root: &str) -> BTreeMap<String, (i64, Vec<[f32; 2]>)> {
    use rerun::external::arrow::array::{Array as _, AsArray as _};
    use rerun::external::arrow::datatypes::Float32Type;
    let step = rerun::TimelineName::from("step");
    let mut latest: BTreeMap<String, (i64, Vec<[f32; 2]>)> = BTreeMap::new();
    for c in &d.chunks {
        let entity = c.entity_path().to_string();
        if !entity.starts_with(&format!("{root}/")) || c.is_static() {
            continue;
        }
        let times = c.timelines()[&step].times_raw();
        let strips = c
            .components()
            .get_array("LineStrips2D:strips".into())
            .expect("strips component");
        for (row, &t) in times.iter().enumerate() {
            if latest.get(&entity).is_some_and(|(seen, _)| *seen >= t) {
                continue;
            }
            let row_strips = strips.value(row);
            let row_strips = row_strips.as_list::<i32>();
            assert_eq!(row_strips.len(), 1, "{entity}: one strip per row");
            let points = row_strips.value(0);
            let points = points.as_fixed_size_list();
            let points = (0..points.len())
                .map(|i| {
                    let p = points.value(i);
                    let p = p.as_primitive::<Float32Type>().values();
                    [p[0], p[1]]
                })
                .collect();
            latest.insert(entity.clone(), (t, points));
        }
    }
    latest
}

#[test]
fn thinned_recording_logs_every_kth_step_and_whole_trajectories() {
    // Past the first trajectory chunk (64 steps), whose end (63) is no multiple of K, and
    // with a last step (69) that is none either.
    const LONG: usize = 70;
    const K: usize = 5;
    let dir = tempfile::tempdir().unwrap();
    let full = decode(&run_with(
        &dir.path().join("full"),
        "window_prior",
        LONG,
        &[],
    ));
    let thin = decode(&run_with(
        &dir.path().join("thin"),
        "window_prior",
        LONG,
        &["--record-every", &K.to_string()],
    ));
    let sorted_steps = |d: &Decoded, e: &str| {
        let mut s = d
            .entities
            .get(e)
            .map(|s| s.steps.clone())
            .unwrap_or_default();
        s.sort_unstable();
        s
    };
    let recorded: Vec<i64> = (0..LONG)
        .filter(|k| k % K == 0 || k + 1 == LONG)
        .map(|k| k as i64)
        .collect();
    assert_eq!(recorded.len(), 15);
    for e in PER_STEP {
        assert_eq!(
            sorted_steps(&full, e),
            (0..LONG as i64).collect::<Vec<_>>(),
            "{e} (K = 1)"
        );
        assert_eq!(sorted_steps(&thin, e), recorded, "{e} (K = {K})");
    }

    // Trajectories: the latest strip of each chunk holds every pose, the same as with K = 1.
    for root in ["/world/truth/trajectory", "/world/estimate/trajectory"] {
        let f = latest_strips(&full, root);
        let t = latest_strips(&thin, root);
        assert_eq!(
            f.keys().collect::<Vec<_>>(),
            [&format!("{root}/00000"), &format!("{root}/00001")]
        );
        assert_eq!(t.keys().collect::<Vec<_>>(), f.keys().collect::<Vec<_>>());
        for (entity, (step, points)) in &f {
            assert_eq!(&t[entity].1, points, "{entity}");
            assert_eq!(t[entity].0, *step, "{entity}: logged when complete");
        }
        // 64 poses in the first chunk; the second starts with its last and adds 6.
        assert_eq!(
            t[&format!("{root}/00000")],
            (63, f[&format!("{root}/00000")].1.clone())
        );
        assert_eq!(t[&format!("{root}/00000")].1.len(), 64);
        assert_eq!(t[&format!("{root}/00001")].1.len(), 1 + LONG - 64);
    }

    // Always logged: static landmarks, the final trajectory and the summary.
    for d in [&full, &thin] {
        assert!(d.entities["/world/truth/landmarks"].static_chunks > 0);
        assert_eq!(
            d.entities["/world/estimate/final_trajectory"].steps,
            [LONG as i64 - 1]
        );
        assert_eq!(
            d.entities["/metrics/summary/online_position_rmse"].steps,
            [LONG as i64 - 1]
        );
    }

    // The cadence is a recording property.
    let record_every = |d: &Decoded| {
        use rerun::external::arrow::array::AsArray as _;
        use rerun::external::arrow::datatypes::UInt64Type;
        let c = d
            .chunks
            .iter()
            .find(|c| c.entity_path().to_string() == "/__properties/swslam")
            .expect("properties");
        let v = c
            .components()
            .get_array("record_every".into())
            .expect("record_every property")
            .value(0);
        v.as_primitive::<UInt64Type>().value(0)
    };
    assert_eq!(record_every(&full), 1);
    assert_eq!(record_every(&thin), K as u64);
}

/// Every log line with the step it is logged at.
fn log_lines(d: &Decoded) -> Vec<(i64, String)> {
    use rerun::external::arrow::array::{Array as _, AsArray as _};
    let step = rerun::TimelineName::from("step");
    let mut out = Vec::new();
    for c in d
        .chunks
        .iter()
        .filter(|c| c.entity_path().to_string() == "/log")
    {
        let Some(times) = c.timelines().get(&step) else {
            continue;
        };
        let text = c
            .components()
            .get_array("TextLog:text".into())
            .expect("log text");
        for (row, &t) in times.times_raw().iter().enumerate() {
            let v = text.value(row);
            let v = v.as_string::<i32>();
            for i in 0..v.len() {
                out.push((t, v.value(i).to_string()));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn a_loop_closure_is_logged_at_the_step_it_happens() {
    // Where the estimator reports the revisits (the library, on the same experiment).
    let mut e = swslam::Experiment::load(Path::new("experiments/seed.toml")).unwrap();
    e.config.motion.steps = 100;
    let (source, _) = swslam::load_source(&mut e, true).unwrap();
    let mut expected: BTreeMap<usize, usize> = BTreeMap::new();
    swslam::run_variant(
        &e,
        &swslam::Variant::builtin(swslam::Mode::WindowMap, e.config.backend.window),
        &source,
        &mut |s: &swslam::Snapshot, _: &swslam::StepMetrics| {
            let n = s
                .events
                .iter()
                .filter(|e| matches!(e, swslam::Event::LoopClosure { .. }))
                .count();
            if n > 0 {
                expected.insert(s.step, n);
            }
        },
    );
    assert!(
        !expected.is_empty(),
        "the circle comes back to its landmarks"
    );

    let dir = tempfile::tempdir().unwrap();
    let d = decode(&run_with(dir.path(), "window_map", 100, &[]));
    let logged: BTreeMap<usize, usize> = log_lines(&d)
        .into_iter()
        .filter(|(_, text)| text.contains("loop closure"))
        .map(|(t, text)| {
            let n: usize = text
                .split("loop closure: ")
                .nth(1)
                .and_then(|r| r.split(' ').next())
                .and_then(|n| n.parse().ok())
                .expect("the line counts its landmarks");
            (t as usize, n)
        })
        .collect();
    assert_eq!(logged, expected);
    // The map outside the window is drawn once the first pose has left.
    let map = &d.entities["/world/map/landmarks"];
    assert_eq!(map.rows, 100);
    assert!(d.entities["/world/map/landmark_covariance"].rows > 0);
    assert_eq!(d.entities["/metrics/loop_closures"].rows, 100);
}
