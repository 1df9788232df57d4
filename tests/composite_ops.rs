//! The path a GPU takes, checked on the CPU: every fused op falls back to its composition of
//! candle ops off the CPU (or in another dtype). This runs Stage 0 (`lwm0`), Stage 1 (`latent`),
//! Stage 2 (GRPO) and `eval --planner model` on `configs/tiny.toml` twice — fused kernels, then
//! with every op forced down its composite path — and requires every logged loss, gradient norm,
//! reward and metric to agree within 1e-4 (relative above 1). Evaluation is greedy (see below).
//!
//! With `LCDRIVE_TEST_DEVICE=cuda:0` (scripts/gpu_check.sh sets it) the second run is the same
//! pipeline on that device instead, where the composite path is the only one.
//!
//! One test in its own binary: the switch is process-wide.
mod common;

use std::path::Path;

use lcdrive::codebook::{training_deltas, Codebook};
use lcdrive::config::{Config, LwmSource};
use lcdrive::eval::evaluate::{run as eval, EvalArgs, EvalPlanner};
use lcdrive::model::sequence::Variant;
use lcdrive::train::stages::{run_grpo, run_sft, GrpoArgs, SftArgs};

/// Every number the pipeline logs (metrics.jsonl of each stage, then eval.json's overall and
/// per-clip metrics), in order, with where it came from; wall-clock fields left out.
fn pipeline(root: &Path, cfg: &Config) -> Vec<(String, f64)> {
    let data = root.join("data");
    common::dataset(&data);
    let train = lcdrive::data::Dataset::open(&data).unwrap().load_split("train").unwrap();
    let cb = root.join("codebook.safetensors");
    Codebook::fit(&training_deltas(&train), &cfg.codebook, cfg.seed).unwrap().save(&cb).unwrap();
    let sft = |stage: u8, variant: Variant, out: &str, init: Option<&Path>| {
        let out = root.join(out);
        let a = SftArgs { init, ..SftArgs::new(stage, variant, &data, &out, &cb) };
        run_sft(cfg, &a).unwrap();
        out
    };
    let s0 = sft(0, Variant::Lwm0, "s0", None);
    let s1 = sft(1, Variant::Latent, "s1", Some(&s0));
    let s2 = root.join("s2");
    let g = GrpoArgs { init: &s1, variant: None, data: &data, out: &s2, codebook: Some(&cb), resume: false };
    run_grpo(cfg, &g).unwrap();
    let ev = root.join("eval");
    let a = EvalArgs::new(
        &data,
        lcdrive::data::Split::Val,
        EvalPlanner::Model { run: &s2, lwm: LwmSource::Pred },
        &ev,
    );
    eval(cfg, &a).unwrap();

    let mut out = Vec::new();
    let mut numbers = |at: &str, v: &serde_json::Value| {
        let obj = v.as_object().unwrap();
        for (k, x) in obj {
            let timing = k.ends_with("_s") || k.contains("per_s") || k == "lr";
            if let (false, Some(x)) = (timing, x.as_f64()) {
                out.push((format!("{at}.{k}"), x));
            }
        }
    };
    for (name, dir) in [("s0", &s0), ("s1", &s1), ("s2", &s2)] {
        let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
        for (i, line) in text.lines().enumerate() {
            numbers(&format!("{name}:{i}"), &serde_json::from_str(line).unwrap());
        }
    }
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ev.join("eval.json")).unwrap()).unwrap();
    numbers("eval.overall", &e["overall"]);
    for (i, c) in e["clips"].as_array().unwrap().iter().enumerate() {
        numbers(&format!("eval.clips[{i}]"), c);
    }
    out
}

#[test]
fn composite_path_matches_the_fused_kernels() {
    // Greedy evaluation: with sampling, a logit that moves by 1e-7 may pick another token and
    // the trajectory then differs by metres, which says nothing about the ops.
    let tiny = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.toml");
    let mut sets = vec!["sampling.temperature=0".to_string()];
    let cfg = Config::load(Some(&tiny), &sets).unwrap();
    let fused_dir = tempfile::tempdir().unwrap();
    let fused = pipeline(fused_dir.path(), &cfg);
    let device = std::env::var("LCDRIVE_TEST_DEVICE").ok().filter(|d| !d.is_empty());
    let composite_dir = tempfile::tempdir().unwrap();
    let composite = match &device {
        Some(d) => {
            sets.push(format!("model.device={d}"));
            pipeline(composite_dir.path(), &Config::load(Some(&tiny), &sets).unwrap())
        }
        None => {
            lcdrive::nn::set_composite_only(true);
            let c = pipeline(composite_dir.path(), &cfg);
            lcdrive::nn::set_composite_only(false);
            c
        }
    };
    println!("second run: {}", device.as_deref().unwrap_or("CPU, composite ops"));

    let names = |v: &[(String, f64)]| v.iter().map(|x| x.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(&fused), names(&composite), "the two runs logged different things");
    // The runs must have logged what they claim: losses of all three stages and the metrics.
    for key in ["s0:0.loss", "s1:0.mse_lwm", "s2:0.reward_mean", "eval.overall.ade"] {
        assert!(fused.iter().any(|(k, _)| k == key), "nothing logged as {key}");
    }
    let mut worst = (0.0f64, String::new());
    for ((k, a), (_, b)) in fused.iter().zip(&composite) {
        let d = (a - b).abs() / a.abs().max(1.0);
        if d > worst.0 {
            worst = (d, format!("{k}: fused {a} vs composite {b}"));
        }
    }
    println!("{} numbers compared; largest difference {:.2e} ({})", fused.len(), worst.0, worst.1);
    assert!(worst.0 <= 1e-4, "fused and composite paths disagree: {}", worst.1);
    // The switch really switched: bit-identical runs would mean the fallbacks never ran.
    assert!(worst.0 > 0.0, "fused and composite runs are bit-identical: the switch did nothing");
}
