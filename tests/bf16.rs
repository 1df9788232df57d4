//! `model.dtype = "bf16"` on the CPU: bf16 activations take the composite ops (as on a GPU) over
//! f32 master weights. One training step by hand checks the loss against f32 from the same seed
//! and that every trainable parameter gets a non-zero f32 gradient; then Stage 0 (`lwm0`),
//! Stage 1 (`latent`), Stage 2 (GRPO) and `eval --planner model` run end to end in bf16 on
//! `configs/tiny.toml`: losses finite and falling, checkpoints (weights and AdamW moments) f32
//! and loadable, generation in bf16.
mod common;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use common::{dataset, losses};

use lcdrive::codebook::{training_deltas, Codebook};
use lcdrive::config::{Config, LwmSource, ModelDtype};
use lcdrive::data::Clip;
use lcdrive::eval::evaluate::{run as eval, EvalArgs, EvalPlanner};
use lcdrive::model::sequence::{Variant, BLOCK};
use lcdrive::train::runner::Objective;
use lcdrive::train::sft::{gt_codes, Sft, Stage1Opts};
use lcdrive::train::stages::{run_grpo, run_sft, GrpoArgs, SftArgs};

fn tiny(sets: &[&str]) -> Config {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Config::load(Some(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.toml")), &sets).unwrap()
}

/// What one hand-made training step of `variant` gives: the loss, the trainable parameters and
/// those with a non-zero gradient.
struct Step {
    loss: f64,
    trainable: BTreeSet<String>,
    with_grad: BTreeSet<String>,
}

fn one_step(cfg: &Config, variant: Variant, train: &[Clip], cb: &Codebook) -> Step {
    let (images, hw) = lcdrive::run::image_geometry(train, "train").unwrap();
    let spec = lcdrive::run::spec(cfg, cb.k(), images, hw);
    let m = lcdrive::run::build(cfg, &spec, &Device::Cpu).unwrap();
    let dt = cfg.model.dtype.dtype();
    let rows: Vec<&Clip> = train.iter().take(2).collect();
    let images = lcdrive::model::inputs::image_batch(&rows, &Device::Cpu).unwrap();
    let ego = lcdrive::model::inputs::ego_batch(&rows, &cfg.vla, &Device::Cpu).unwrap();
    let prefix = m.vla.embed_prefix(&images, &ego).unwrap();
    assert_eq!(prefix.dtype(), dt, "the activations run in model.dtype");
    assert_eq!(m.vla.decoder.forward_embeds(&prefix, 0, None).unwrap().dtype(), dt);
    assert_eq!(m.vla.decoder.new_cache(1, 4).unwrap().dtype(), dt, "the KV cache too");
    let codes = gt_codes(cb, train);
    // Stage 1's proposals: each clip's own first K blocks of GT codes on every branch.
    let bank = (variant == Variant::Latent).then(|| {
        let n = cfg.vla.k * BLOCK;
        codes.iter().map(|c| vec![c[..n].to_vec(); cfg.vla.b]).collect::<Vec<_>>()
    });
    let mut sft = Sft {
        vla: &m.vla,
        lwm: variant.uses_lwm().then_some(&m.lwm),
        codebook: cb,
        layout: spec.layout_spec(variant, 0).build(&spec.vocab()),
        train,
        val: train,
        train_codes: codes.clone(),
        val_codes: codes,
        bank,
        stage1: Stage1Opts {
            lambda: cfg.train.lambda_lwm,
            lwm_loss: cfg.train.lwm_loss,
            proposal_ce: cfg.train.proposal_ce_weight,
            stop_grad_targets: cfg.train.stop_grad_targets,
        },
        val_batch: cfg.train.val_batch,
        val_ade_clips: 0,
        token_noise: 0.0,
    };
    let batch: Vec<usize> = (0..cfg.train.stage0.batch).collect();
    let (loss, _) = sft.loss(&batch, &mut lcdrive::rng::rng_for(0, "bf16-test", 0)).unwrap();
    assert_eq!(loss.dtype(), DType::F32, "the loss is f32");
    let grads = loss.backward().unwrap();
    let (mut trainable, mut with_grad) = (BTreeSet::new(), BTreeSet::new());
    for (name, v) in lcdrive::nn::params::sorted_params(&m.varmap) {
        assert_eq!(v.dtype(), DType::F32, "{name}: master weights are f32");
        if cfg.train.train_lwm || !name.starts_with(lcdrive::lwm::PREFIX) {
            trainable.insert(name.clone());
        }
        if let Some(g) = grads.get(v.as_tensor()) {
            assert_eq!(g.dtype(), DType::F32, "{name}: the gradient lands in f32");
            if g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0 {
                with_grad.insert(name);
            }
        }
    }
    Step { loss: loss.to_scalar::<f32>().unwrap() as f64, trainable, with_grad }
}

#[test]
fn bf16_trains_over_f32_master_weights() {
    let t0 = std::time::Instant::now();
    let root = tempfile::tempdir().unwrap();
    let data = root.path().join("data");
    dataset(&data);
    let f32c = tiny(&[]);
    let cfg = tiny(&["model.dtype=bf16"]);
    assert_eq!((f32c.model.dtype, cfg.model.dtype), (ModelDtype::F32, ModelDtype::Bf16));
    let train = lcdrive::data::Dataset::open(&data).unwrap().load_split("train").unwrap();
    let cb = Codebook::fit(&training_deltas(&train), &cfg.codebook, cfg.seed).unwrap();
    let cb_path = root.path().join("codebook.safetensors");
    cb.save(&cb_path).unwrap();

    // One step by hand, against f32 from the same seed.
    for variant in [Variant::Lwm0, Variant::Latent] {
        let a = one_step(&f32c, variant, &train, &cb);
        let b = one_step(&cfg, variant, &train, &cb);
        let rel = (b.loss - a.loss).abs() / a.loss.abs();
        println!("{variant:?}: loss f32 {:.6} bf16 {:.6} (rel {rel:.2e})", a.loss, b.loss);
        assert!(b.loss.is_finite() && rel < 1e-2, "{variant:?}: bf16 loss {} vs f32 {}", b.loss, a.loss);
        assert_ne!(a.loss, b.loss, "{variant:?}: bf16 must not be the f32 path");
        assert_eq!(a.with_grad, b.with_grad, "{variant:?}: bf16 reaches other parameters than f32");
        // f_phi has a loss term only in Stage 1 (the latent MSE).
        let missing: Vec<&String> = b
            .trainable
            .iter()
            .filter(|n| !b.with_grad.contains(*n))
            .filter(|n| variant == Variant::Latent || !n.starts_with("vla.lwm_head"))
            .collect();
        assert!(missing.is_empty(), "{variant:?}: no gradient on {missing:?}");
    }
    println!("one step each: {:.1} s", t0.elapsed().as_secs_f64());

    // The pipeline in bf16.
    let sft = |stage: u8, variant: Variant, out: &str, init: Option<&Path>| -> PathBuf {
        let out = root.path().join(out);
        let a = SftArgs { init, ..SftArgs::new(stage, variant, &data, &out, &cb_path) };
        println!("{}", run_sft(&cfg, &a).unwrap());
        out
    };
    let finite_and_falling = |run: &Path, key: &str| {
        let l = losses(run, key);
        assert!(l.len() >= 2 && l.iter().all(|v| v.is_finite()), "{key}: {l:?}");
        assert!(l.last().unwrap() < l.first().unwrap(), "{key} must fall: {l:?}");
    };
    let s0 = sft(0, Variant::Lwm0, "s0", None);
    finite_and_falling(&s0, "loss");
    let s1 = sft(1, Variant::Latent, "s1", Some(&s0));
    finite_and_falling(&s1, "loss");
    finite_and_falling(&s1, "ce_prop");
    // Checkpoints hold f32 weights and f32 AdamW moments, and the run loads back in bf16.
    for run in [&s0, &s1] {
        let l = lcdrive::run::checkpoint::load_latest(run, &Device::Cpu).unwrap().unwrap();
        assert!(l.tensors.keys().any(|k| k.starts_with("optim/")), "no optimiser state saved");
        for (name, t) in &l.tensors {
            if name.starts_with("model/") || name.starts_with("optim/") {
                assert_eq!(t.dtype(), DType::F32, "{}: {name}", run.display());
            }
        }
        let (m, _, _) = lcdrive::run::load_run(run, &Device::Cpu).unwrap();
        assert_eq!(m.vla.dtype(), DType::BF16, "the run's config keeps model.dtype");
    }
    println!("stages 0 and 1: {:.1} s", t0.elapsed().as_secs_f64());

    // Stage 2 (rollouts with the bf16 KV cache) and greedy evaluation.
    let s2 = root.path().join("s2");
    let g =
        GrpoArgs { init: &s1, variant: None, data: &data, out: &s2, codebook: Some(&cb_path), resume: false };
    println!("{}", run_grpo(&cfg, &g).unwrap());
    let rewards = losses(&s2, "reward_mean");
    assert!(!rewards.is_empty() && rewards.iter().all(|r| r.is_finite()), "{rewards:?}");
    let ev = root.path().join("eval");
    let a = EvalArgs::new(
        &data,
        lcdrive::data::Split::Val,
        EvalPlanner::Model { run: &s2, lwm: LwmSource::Pred },
        &ev,
    );
    eval(&cfg, &a).unwrap();
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ev.join("eval.json")).unwrap()).unwrap();
    let ade = &e["overall"]["ade"];
    assert!(ade.as_f64().is_some_and(f64::is_finite), "eval ade {ade}");
    println!("all: {:.1} s", t0.elapsed().as_secs_f64());
}
