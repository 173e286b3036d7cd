//! A recording written by `swslam run` decodes back with the rerun crate and holds every
//! entity of the recording contract with one row per step.

use rerun::external::re_log_encoding::DecoderApp;
use rerun::log::{Chunk, LogMsg};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

const STEPS: usize = 30;

#[derive(Default, Debug)]
struct EntityStats {
    rows: usize,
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
    let reader = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut entities: BTreeMap<String, EntityStats> = BTreeMap::new();
    let mut chunks = Vec::new();
    let mut timelines = std::collections::BTreeSet::new();
    let step = rerun::TimelineName::from("step");
    for msg in DecoderApp::decode_lazy(reader) {
        let LogMsg::ArrowMsg(store_id, arrow) = msg.unwrap() else {
            continue;
        };
        if !store_id.is_recording() {
            continue;
        }
        let chunk = Chunk::from_arrow_msg(&arrow).unwrap();
        let e = entities.entry(chunk.entity_path().to_string()).or_default();
        for name in chunk.timelines().keys() {
            timelines.insert(name.to_string());
        }
        if chunk.is_static() {
            e.static_chunks += 1;
        } else if let Some(tc) = chunk.timelines().get(&step) {
            e.rows += tc.num_rows();
        }
        chunks.push(chunk);
    }
    Decoded {
        entities,
        chunks,
        timelines,
    }
}

fn run(out: &Path, variant: &str) -> std::path::PathBuf {
    let status = Command::new(env!("CARGO_BIN_EXE_swslam"))
        .args([
            "run",
            "experiments/seed.toml",
            "--variant",
            variant,
            "--quiet",
            "--steps",
        ])
        .arg(STEPS.to_string())
        .arg("--out")
        .arg(out)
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

    let per_step = [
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
    for e in per_step {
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
    for c in d
        .chunks
        .iter()
        .filter(|c| c.entity_path().to_string() == "/world/window/landmarks")
    {
        let ids = c.components().get_array("ids".into()).unwrap();
        let cov = c.components().get_array("covariance".into()).unwrap();
        for row in 0..ids.len() {
            let n = ids.value(row).len();
            assert!(n > 0);
            assert_eq!(cov.value(row).len(), 4 * n);
        }
    }
}

#[test]
fn frontend_only_recording_decodes() {
    let dir = tempfile::tempdir().unwrap();
    let d = decode(&run(dir.path(), "frontend_only"));
    assert_eq!(d.entities["/world/estimate/pose"].rows, STEPS);
    // The front-end solves from step 1 on.
    assert_eq!(d.entities["/metrics/residual/after"].rows, STEPS - 1);
}
