//! The privileged reference planners through the binary, on `configs/tiny.toml`: `train
//! privileged --inputs …` trains with `[train.stage0]`'s schedule (at `privileged.lr`) and refuses flags that are not
//! its own; `eval --planner model --run` and `sim --planner model --run` recognise the run; a resume
//! with other inputs is refused.
mod common;

use std::path::Path;

use common::{dataset, lcdrive};

fn tiny() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.toml").display().to_string()
}

fn text(o: &std::process::Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

#[test]
fn trains_evaluates_and_refuses_what_is_not_its_own() {
    let root = tempfile::tempdir().unwrap();
    let data = root.path().join("data");
    dataset(&data);
    let (cfg, d) = (tiny(), data.display().to_string());
    let run = root.path().join("priv-agents");
    let r = run.display().to_string();
    let train = |extra: &[&str]| {
        let mut a = vec!["train", "privileged", "--config", &cfg, "--data", &d, "--out", &r];
        a.extend_from_slice(extra);
        lcdrive(&a)
    };
    let o = train(&[]);
    assert!(!o.status.success() && text(&o).contains("--inputs <INPUTS>"), "{}", text(&o));
    let o = train(&["--inputs", "ego", "--codebook", "cb.safetensors"]);
    assert!(!o.status.success() && text(&o).contains("unexpected argument '--codebook'"), "{}", text(&o));
    let o = lcdrive(&["train", "stage0", "--inputs", "ego", "--config", &cfg, "--data", &d, "--out", &r]);
    assert!(!o.status.success() && text(&o).contains("unexpected argument '--inputs'"), "{}", text(&o));
    assert!(!run.exists(), "a refused command writes nothing");

    let o = train(&["--inputs", "ego-agents"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("stage privileged-ego-agents: 12 steps on 24 clips"), "{}", text(&o));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("privileged.json")).unwrap()).unwrap();
    assert_eq!(info["inputs"], "ego-agents");
    assert_eq!(lcdrive::run::checkpoint::list(&run).unwrap().last(), Some(&12));
    // Stage 0's steps and schedule at the planner's own peak lr (privileged.lr 1e-3, not 3e-3).
    let lr = common::losses(&run, "lr");
    let top = lr.iter().cloned().fold(0.0, f64::max);
    assert!(top <= 1e-3 + 1e-12 && top > 5e-4, "{lr:?}");
    // Another run into the same directory needs --resume; resuming as the ego-only planner is refused.
    let o = train(&["--inputs", "ego-agents"]);
    assert!(!o.status.success() && text(&o).contains("--resume"), "{}", text(&o));
    let o = train(&["--inputs", "ego", "--resume"]);
    assert!(!o.status.success() && text(&o).contains("privileged-ego-agents"), "{}", text(&o));

    let out = root.path().join("eval");
    let ev = |extra: &[&str]| {
        let o = out.display().to_string();
        let mut a =
            vec!["eval", "--config", &cfg, "--data", &d, "--planner", "model", "--run", &r, "--out", &o];
        a.extend_from_slice(extra);
        lcdrive(&a)
    };
    let o = ev(&["--lwm", "gt"]);
    assert!(!o.status.success() && text(&o).contains("no LWM tokens"), "{}", text(&o));
    let o = ev(&[]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("| privileged (ego + agents) |"), "{}", text(&o));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).unwrap()).unwrap();
    assert_eq!(v["planner"], "privileged (ego + agents)");
    assert_eq!(
        (v["privileged"]["inputs"].as_str(), v["privileged"]["step"].as_u64()),
        (Some("ego-agents"), Some(12))
    );
    assert!(v.get("model").is_none());
    // Deterministic: every sample of a clip is the same trajectory.
    for c in v["clips"].as_array().unwrap() {
        let s: Vec<f64> = c["sample_ade"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        assert!(s.len() == 6 && s.iter().all(|x| *x == s[0]), "{s:?}");
    }
    // Closed loop, in the synthetic world: it drives (no camera), and closed_loop.json says
    // which run it was.
    let world = root.path().join("world");
    let w = world.display().to_string();
    let o = lcdrive(&["data", "synth", "--config", &cfg, "--set", "data.train_clips=0", "--out", &w]);
    assert!(o.status.success(), "{}", text(&o));
    let sim_out = root.path().join("sim");
    let sim = |extra: &[&str]| {
        let o = sim_out.display().to_string();
        let mut a = vec!["sim", "--config", &cfg, "--data", &w, "--planner", "model", "--run", &r];
        a.extend_from_slice(&["--limit", "3", "--out", &o]);
        a.extend_from_slice(extra);
        lcdrive(&a)
    };
    let o = sim(&["--lwm", "gt"]);
    assert!(!o.status.success() && text(&o).contains("no LWM tokens"), "{}", text(&o));
    let o = sim(&[]);
    assert!(o.status.success(), "{}", text(&o));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(sim_out.join("closed_loop.json")).unwrap()).unwrap();
    assert_eq!(v["planner"], "privileged (ego + agents)");
    assert_eq!(v["privileged"]["inputs"], "ego-agents");
    assert_eq!((v["ego"].as_str(), v["clips"].as_array().unwrap().len()), (Some("tracker"), 3));
    assert!(v.get("model").is_none());
}
