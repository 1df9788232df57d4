//! Stage 0 (none, lwm0) and Stage 1 (latent) end to end on `configs/tiny.toml`, through the
//! library: losses fall, LWM_0 prediction improves, the proposal bank is built once and reused;
//! then Stage 2 (GRPO) from the Stage-1 run, whose directory then holds the whole model.
mod common;

use std::path::Path;

use common::{dataset, losses};

use lcdrive::codebook::{training_deltas, Codebook};
use lcdrive::config::Config;
use lcdrive::model::sequence::Variant;
use lcdrive::run::{load_run, RunInfo};
use lcdrive::train::stages::{run_grpo, run_sft, GrpoArgs, SftArgs};

#[test]
fn stages_0_1_2_train_and_reuse_the_bank() {
    let root = tempfile::tempdir().unwrap();
    let data = root.path().join("data");
    dataset(&data);
    let cfg =
        Config::load(Some(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.toml")), &[]).unwrap();
    let train = lcdrive::data::Dataset::open(&data).unwrap().load_split("train").unwrap();
    let cb = Codebook::fit(&training_deltas(&train), &cfg.codebook, cfg.seed).unwrap();
    let cb_path = root.path().join("codebook.safetensors");
    cb.save(&cb_path).unwrap();
    let run = |stage: u8, variant: Variant, out: &str, init: Option<&Path>| {
        let out = root.path().join(out);
        let s =
            run_sft(&cfg, &SftArgs { init, ..SftArgs::new(stage, variant, &data, &out, &cb_path) }).unwrap();
        println!("{s}");
        (out, s)
    };
    let (none, _) = run(0, Variant::None, "s0-none", None);
    let l = losses(&none, "loss");
    assert!(l.last().unwrap() < l.first().unwrap(), "stage 0 none: loss {l:?}");
    let (lwm0, _) = run(0, Variant::Lwm0, "s0-lwm0", None);
    let l = losses(&lwm0, "loss");
    assert!(l.last().unwrap() < l.first().unwrap(), "stage 0 lwm0: loss {l:?}");
    // Stage 1 from the LWM0 model, which also samples the proposal bank.
    let (s1, summary) = run(1, Variant::Latent, "s1", Some(&lwm0));
    assert!(summary.contains("bank built:"), "{summary}");
    let ce = losses(&s1, "ce_prop");
    assert!(ce.last().unwrap() < ce.first().unwrap(), "stage 1 proposal CE {ce:?}");
    let mse = losses(&s1, "mse_lwm0");
    assert!(mse.last().unwrap() < mse.first().unwrap(), "LWM_0 prediction must improve: {mse:?}");
    assert!(losses(&s1, "val_loss").len() == 1);
    let banks: Vec<_> = std::fs::read_dir(lwm0.join("proposal_bank")).unwrap().collect();
    assert_eq!(banks.len(), 1);
    // A second Stage-1 run with the same teacher reuses the bank.
    let (_, summary) = run(1, Variant::Latent, "s1-again", Some(&lwm0));
    assert!(summary.contains("bank reused:"), "{summary}");
    // Stage 2 from the Stage-1 run: rewards are logged, the frozen LWM and f_phi are checkpointed
    // too, so the run directory rebuilds the whole model on its own.
    let s2 = root.path().join("s2");
    let grpo = |cfg: &Config, out: &Path| {
        run_grpo(
            cfg,
            &GrpoArgs { init: &s1, variant: None, data: &data, out, codebook: Some(&cb_path), resume: false },
        )
    };
    let summary = grpo(&cfg, &s2).unwrap();
    println!("{summary}");
    assert!(summary.contains("stage 2-latent") && summary.contains("val ade"), "{summary}");
    let rewards = losses(&s2, "reward_mean");
    assert_eq!(rewards.len(), cfg.train.stage2.steps, "one reward line per step");
    assert!(rewards.iter().all(|r| r.is_finite() && *r < 0.0), "R = -ADE: {rewards:?}");
    assert_eq!(RunInfo::read(&s2).unwrap().stage, "2");
    let (m2, _, _) = load_run(&s2, &candle_core::Device::Cpu).unwrap();
    let (m1, _, _) = load_run(&s1, &candle_core::Device::Cpu).unwrap();
    let get = |m: &lcdrive::run::Model, prefix: &str| -> Vec<f32> {
        lcdrive::nn::params::sorted_params(&m.varmap)
            .into_iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .flat_map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect::<Vec<f32>>()
    };
    for prefix in ["lwm.", "vla.lwm_head", "decoder."] {
        assert!(!get(&m1, prefix).is_empty(), "no parameters under `{prefix}`");
    }
    assert_eq!(get(&m2, "lwm."), get(&m1, "lwm."), "the LWM is frozen in stage 2");
    assert_eq!(get(&m2, "vla.lwm_head"), get(&m1, "vla.lwm_head"), "f_phi gets no stage-2 gradient");
    assert_ne!(get(&m2, "decoder."), get(&m1, "decoder."), "GRPO must move the decoder");
    // Stage 2 insists on its update size and on the init run's architecture.
    let mut bad = cfg.clone();
    bad.grpo.completions_per_update = 16;
    let err = grpo(&bad, &root.path().join("bad2")).unwrap_err();
    assert!(format!("{err:#}").contains("grpo.completions_per_update"), "{err:#}");
    let mut bad = cfg.clone();
    bad.vla.lwm_head_hidden += 1;
    let err = grpo(&bad, &root.path().join("bad3")).unwrap_err();
    assert!(format!("{err:#}").contains("[vla]"), "{err:#}");
    // Stage 1 refuses to start without a Stage-0 model, and stage 0 refuses the latent variant.
    let out = root.path().join("bad");
    let err = run_sft(
        &cfg,
        &SftArgs {
            stage: 0,
            variant: Variant::Latent,
            data: &data,
            out: &out,
            codebook: &cb_path,
            lwm_dir: None,
            vit_dir: None,
            init: None,
            teacher: None,
            resume: false,
        },
    )
    .unwrap_err();
    assert!(format!("{err:#}").contains("variant"), "{err:#}");
}

fn tiny(sets: &[&str]) -> Config {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Config::load(Some(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.toml")), &sets).unwrap()
}

/// The toy dataset and its codebook under `root`.
fn data_and_codebook(root: &Path, cfg: &Config) -> (std::path::PathBuf, std::path::PathBuf) {
    let data = root.join("data");
    dataset(&data);
    let train = lcdrive::data::Dataset::open(&data).unwrap().load_split("train").unwrap();
    let cb = Codebook::fit(&training_deltas(&train), &cfg.codebook, cfg.seed).unwrap();
    let cb_path = root.join("codebook.safetensors");
    cb.save(&cb_path).unwrap();
    (data, cb_path)
}

struct Sft<'a> {
    data: &'a Path,
    codebook: &'a Path,
}

impl Sft<'_> {
    fn run(
        &self,
        cfg: &Config,
        stage: u8,
        variant: Variant,
        out: &Path,
        init: Option<&Path>,
        resume: bool,
    ) -> anyhow::Result<String> {
        run_sft(
            cfg,
            &SftArgs {
                stage,
                variant,
                data: self.data,
                out,
                codebook: self.codebook,
                lwm_dir: None,
                vit_dir: None,
                init,
                teacher: None,
                resume,
            },
        )
    }
}

/// A refused command leaves the run directory byte for byte as it was, and the run still loads.
#[test]
fn a_refused_resume_leaves_the_run_as_it_was() {
    let root = tempfile::tempdir().unwrap();
    let cfg = tiny(&[]);
    let (data, codebook) = data_and_codebook(root.path(), &cfg);
    let sft = Sft { data: &data, codebook: &codebook };
    let run0 = root.path().join("s0");
    sft.run(&cfg, 0, Variant::None, &run0, None, false).unwrap();
    // A line past the last checkpoint, as a killed run leaves it (a resume that goes ahead drops it).
    let mut log = std::fs::read_to_string(run0.join("metrics.jsonl")).unwrap();
    log.push_str("{\"stage\":\"0-none\",\"step\":13,\"loss\":1.0}\n");
    std::fs::write(run0.join("metrics.jsonl"), log).unwrap();
    let before = common::file_bytes(&run0);
    // --resume with another model size: refused, naming the key.
    let wide = tiny(&["model.decoder.hidden_size=96"]);
    let err = format!("{:#}", sft.run(&wide, 0, Variant::None, &run0, None, true).unwrap_err());
    assert!(err.contains("model.decoder.hidden_size"), "{err}");
    assert!(common::file_bytes(&run0) == before, "a refused --resume changed the run directory");
    // Without --resume a directory that holds checkpoints is refused, and left alone too.
    let err = format!("{:#}", sft.run(&cfg, 0, Variant::None, &run0, None, false).unwrap_err());
    assert!(err.contains("--resume"), "{err}");
    assert!(common::file_bytes(&run0) == before, "a refused start changed the run directory");
    // --resume with another codebook (same size, other data): refused, naming it.
    let val = lcdrive::data::Dataset::open(&data).unwrap().load_split("val").unwrap();
    let other_cb = root.path().join("other-codebook.safetensors");
    Codebook::fit(&training_deltas(&val), &cfg.codebook, cfg.seed).unwrap().save(&other_cb).unwrap();
    let other = Sft { data: &data, codebook: &other_cb };
    let err = format!("{:#}", other.run(&cfg, 0, Variant::None, &run0, None, true).unwrap_err());
    assert!(err.contains("codebook") && err.contains("other-codebook"), "{err}");
    assert!(common::file_bytes(&run0) == before, "a refused --resume changed the run directory");
    load_run(&run0, &candle_core::Device::Cpu).unwrap();

    // Stage 2 likewise.
    let cfg2 = tiny(&["train.stage2.steps=2"]);
    let s2 = root.path().join("s2");
    let grpo = |cfg: &Config, resume: bool| {
        run_grpo(cfg, &GrpoArgs { init: &run0, variant: None, data: &data, out: &s2, codebook: None, resume })
    };
    grpo(&cfg2, false).unwrap();
    let before = common::file_bytes(&s2);
    let other = tiny(&["train.stage2.steps=2", "train.stage2.lr=2e-4"]);
    let err = format!("{:#}", grpo(&other, true).unwrap_err());
    assert!(err.contains("train.stage2.lr"), "{err}");
    assert!(common::file_bytes(&s2) == before, "a refused stage-2 --resume changed the run directory");
    load_run(&s2, &candle_core::Device::Cpu).unwrap();
}

/// `--init` from a run of another model size names the config key and both values.
#[test]
fn init_from_another_model_size_names_the_key() {
    let root = tempfile::tempdir().unwrap();
    let cfg = tiny(&[]);
    let (data, codebook) = data_and_codebook(root.path(), &cfg);
    let sft = Sft { data: &data, codebook: &codebook };
    let run0 = root.path().join("s0-lwm0");
    sft.run(&cfg, 0, Variant::Lwm0, &run0, None, false).unwrap();
    let wide = tiny(&["model.decoder.hidden_size=96"]);
    let want = "`model.decoder.hidden_size`: init run 64 vs now 96";
    let s1 = root.path().join("s1");
    let err = format!("{:#}", sft.run(&wide, 1, Variant::Latent, &s1, Some(&run0), false).unwrap_err());
    assert!(err.contains(want) && err.contains("s0-lwm0"), "{err}");
    assert!(!s1.exists(), "a refused stage 1 created its run directory");
    let s2 = root.path().join("s2");
    let err = format!(
        "{:#}",
        run_grpo(
            &wide,
            &GrpoArgs { init: &run0, variant: None, data: &data, out: &s2, codebook: None, resume: false }
        )
        .unwrap_err()
    );
    assert!(err.contains("[model]") && err.contains(want), "{err}");
    assert!(!s2.exists(), "a refused stage 2 created its run directory");
}
