//! End-to-end runs of the built binary: `codebook fit` then `eval` with every baseline planner.
mod common;

use common::{eval_dataset, lcdrive, ok};

use std::path::Path;

fn overall(dir: &Path) -> serde_json::Value {
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("eval.json")).unwrap()).unwrap();
    v["overall"].clone()
}

#[test]
fn fit_then_eval_every_baseline() {
    let t = tempfile::tempdir().unwrap();
    let (data, runs) = (t.path().join("data"), t.path().join("runs"));
    eval_dataset(&data);
    let d = data.to_str().unwrap();
    let cb = runs.join("cb.safetensors");
    let cbs = cb.to_str().unwrap();
    let npy = runs.join("points.npy");
    let out = ok(&[
        "codebook",
        "fit",
        "--data",
        d,
        "--out-file",
        cbs,
        "--set",
        "codebook.k=24",
        "--export-points",
        npy.to_str().unwrap(),
    ]);
    assert!(out.contains("split val: reconstruction") && out.contains("codes used"), "{out}");
    // .npy: 40 train clips × 64 Δ-poses × 3 f64 after a 64-byte-aligned header.
    let n = std::fs::read(&npy).unwrap();
    assert_eq!(&n[..6], b"\x93NUMPY");
    assert_eq!(n.len() - (10 + u16::from_le_bytes([n[8], n[9]]) as usize), 40 * 64 * 3 * 8);

    let eval = |planner: &str, extra: &[&str]| {
        let o = runs.join(planner);
        let mut a =
            vec!["eval", "--data", d, "--planner", planner, "--out", o.to_str().unwrap(), "--seed", "3"];
        a.extend_from_slice(extra);
        (ok(&a), overall(&o))
    };
    let (tables, gt) = eval("gt", &[]);
    assert!(
        tables.contains("| Planner | ADE ↓ | OffRoad@2.5 ↓") && tables.contains("| **Overall** |"),
        "{tables}"
    );
    assert!(tables.contains("OffRoad over 9 clips with a map; 3 clips have none"), "{tables}");
    assert_eq!(gt["ade"], 0.0);
    assert_eq!((gt["clips"].as_u64(), gt["no_map_clips"].as_u64()), (Some(12), Some(3)));
    let (_, cbgt) = eval("codebook-gt", &["--codebook", cbs]);
    let ade = cbgt["ade"].as_f64().unwrap();
    assert!(ade > 1e-4 && ade < 0.5, "codebook floor {ade}");
    let (_, cv) = eval("constant-velocity", &[]);
    assert!(cv["ade"].as_f64().unwrap() > 1.0, "curved toy clips are not constant velocity: {cv}");
    // Same seed, same output.
    let again = runs.join("gt2");
    ok(&["eval", "--data", d, "--planner", "gt", "--out", again.to_str().unwrap(), "--seed", "3"]);
    assert_eq!(
        std::fs::read(runs.join("gt/eval.json")).unwrap(),
        std::fs::read(again.join("eval.json")).unwrap()
    );

    // Clear errors.
    let o = lcdrive(&["eval", "--data", d, "--planner", "codebook-gt", "--out", "/tmp/x"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--codebook <CODEBOOK>"));
    let o = lcdrive(&["eval", "--data", d, "--planner", "oracle", "--out", "/tmp/x"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("'oracle'"), "{err}");
    assert!(err.contains("gt, codebook-gt, constant-velocity, model"), "the choices are listed: {err}");
    let o = lcdrive(&["eval", "--data", d, "--split", "holdout", "--planner", "gt", "--out", "/tmp/x"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("'holdout'") && err.contains("train, val, test"), "{err}");
    // A dataset written without a test split says so, with the splits it has.
    let o = lcdrive(&["eval", "--data", d, "--split", "test", "--planner", "gt", "--out", "/tmp/x"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("no split `test` (has: train, val)"), "{err}");
    let o = lcdrive(&["eval", "--data", d, "--planner", "gt", "--run", d, "--out", "/tmp/x"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--run is for --planner model (got --planner gt)"), "{err}");
    let o = lcdrive(&["eval", "--data", d, "--planner", "model", "--out", "/tmp/x"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--run <RUN>"), "{err}");
}
