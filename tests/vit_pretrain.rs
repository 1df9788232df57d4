//! The pretrained, frozen ViT end to end on `configs/tiny.toml`: `train vit` learns the
//! BEV grid (loss falls, the probe table is written, a killed run resumes to the same weights),
//! Stage 0 with `vit.trainable = false` starts from it, never changes it, and refuses to start
//! without it; Stage 1 inherits it through `--init`.
mod common;

use std::path::Path;

use common::{dataset, losses};

use lcdrive::codebook::{training_deltas, Codebook};
use lcdrive::config::Config;
use lcdrive::model::sequence::Variant;
use lcdrive::nn::params::read_safetensors;
use lcdrive::train::stages::{run_sft, SftArgs};

fn tiny(sets: &[&str]) -> Config {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Config::load(Some(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.toml")), &sets).unwrap()
}

/// The `vit.*` tensors of a safetensors file, as f32 vectors by name.
fn vit_tensors(path: &Path, prefix: &str) -> Vec<(String, Vec<f32>)> {
    let (tensors, _) = read_safetensors(path, &candle_core::Device::Cpu).unwrap();
    let mut v: Vec<(String, Vec<f32>)> = tensors
        .into_iter()
        .filter_map(|(n, t)| {
            n.strip_prefix(prefix)
                .filter(|rest| rest.starts_with("vit."))
                .map(|rest| (rest.to_string(), t.flatten_all().unwrap().to_vec1().unwrap()))
        })
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[test]
fn pretrained_vit_is_frozen_through_the_stages() {
    let root = tempfile::tempdir().unwrap();
    let data = root.path().join("data");
    dataset(&data);
    let vit_dir = root.path().join("vit");
    let cfg = tiny(&[]);
    let report = lcdrive::train::vit::run(&cfg, &data, &vit_dir, false).unwrap();
    println!("{}", report.summary());
    let l = losses(&vit_dir, "loss");
    assert!(l.last().unwrap() < l.first().unwrap(), "vit pretraining loss {l:?}");
    assert_eq!(report.probe.len(), 3);
    let drivable = &report.probe[0];
    assert!(drivable.cells > 0 && drivable.bce.is_finite() && drivable.prior_bce > 0.0, "{drivable:?}");
    for f in ["vit.safetensors", "vit_config.json", "pretrain_report.json"] {
        assert!(vit_dir.join(f).exists(), "{f}");
    }
    // Killed after its first checkpoint: resuming gives the uninterrupted run's weights.
    let part = root.path().join("vit-part");
    let first =
        std::fs::read_dir(vit_dir.join("checkpoints")).unwrap().map(|e| e.unwrap().path()).min().unwrap();
    let dst = part.join("checkpoints").join(first.file_name().unwrap());
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(&first).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
    }
    lcdrive::train::vit::run(&cfg, &data, &part, true).unwrap();
    assert_eq!(
        std::fs::read(vit_dir.join("vit.safetensors")).unwrap(),
        std::fs::read(part.join("vit.safetensors")).unwrap(),
        "a resumed ViT pretraining diverged from the uninterrupted run"
    );

    let train = lcdrive::data::Dataset::open(&data).unwrap().load_split("train").unwrap();
    let cb = Codebook::fit(&training_deltas(&train), &cfg.codebook, cfg.seed).unwrap();
    let cb_path = root.path().join("codebook.safetensors");
    cb.save(&cb_path).unwrap();
    let frozen = tiny(&["vit.trainable=false"]);
    // Frozen without a pretrained ViT: refused, naming the key and the flag.
    let s0 = root.path().join("s0");
    let err = run_sft(&frozen, &SftArgs::new(0, Variant::None, &data, &s0, &cb_path)).unwrap_err();
    let msg = format!("{err:#}");
    assert!(msg.contains("vit.trainable") && msg.contains("--vit-dir"), "{msg}");
    assert!(!s0.exists(), "a refused command must not create the run directory");
    let summary = run_sft(
        &frozen,
        &SftArgs { vit_dir: Some(&vit_dir), ..SftArgs::new(0, Variant::None, &data, &s0, &cb_path) },
    )
    .unwrap();
    println!("{summary}");
    let l = losses(&s0, "loss");
    assert!(l.last().unwrap() < l.first().unwrap(), "stage 0 on cached features: loss {l:?}");
    let pretrained = vit_tensors(&vit_dir.join("vit.safetensors"), "");
    assert!(!pretrained.is_empty());
    let newest = |run: &Path| {
        let dir =
            std::fs::read_dir(run.join("checkpoints")).unwrap().map(|e| e.unwrap().path()).max().unwrap();
        dir.join("weights.safetensors")
    };
    let after = vit_tensors(&newest(&s0), "model/");
    assert_eq!(after, pretrained, "the frozen ViT changed in Stage 0");
    // The same Stage 0 with the ViT trainable moves it.
    let s0t = root.path().join("s0-trainable");
    run_sft(
        &cfg,
        &SftArgs { vit_dir: Some(&vit_dir), ..SftArgs::new(0, Variant::None, &data, &s0t, &cb_path) },
    )
    .unwrap();
    assert_ne!(vit_tensors(&newest(&s0t), "model/"), pretrained, "a trainable ViT must train");
    // Stage 1 inherits the frozen ViT from its --init run (no --vit-dir) and keeps it.
    let s0l = root.path().join("s0-lwm0");
    run_sft(
        &frozen,
        &SftArgs { vit_dir: Some(&vit_dir), ..SftArgs::new(0, Variant::Lwm0, &data, &s0l, &cb_path) },
    )
    .unwrap();
    let s1 = root.path().join("s1");
    run_sft(&frozen, &SftArgs { init: Some(&s0l), ..SftArgs::new(1, Variant::Latent, &data, &s1, &cb_path) })
        .unwrap();
    assert_eq!(vit_tensors(&newest(&s1), "model/"), pretrained, "the frozen ViT changed in Stage 1");
    let s1_both = root.path().join("s1-both");
    let both = SftArgs {
        vit_dir: Some(&vit_dir),
        init: Some(&s0l),
        ..SftArgs::new(1, Variant::Latent, &data, &s1_both, &cb_path)
    };
    assert!(format!("{:#}", run_sft(&frozen, &both).unwrap_err()).contains("--vit-dir"));
}
