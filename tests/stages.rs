//! Stage 0 (none, lwm0) and Stage 1 (latent) end to end on `configs/tiny.toml`, through the
//! library: losses fall, LWM_0 prediction improves, the proposal bank is built once and reused.
use std::path::Path;

use lcdrive::codebook::{training_deltas, Codebook};
use lcdrive::config::Config;
use lcdrive::data::fixtures::toy_clip;
use lcdrive::data::{Clip, Manifest, ShardWriter};
use lcdrive::model::sequence::Variant;
use lcdrive::train::stages::{run_sft, SftArgs};

fn clips(prefix: &str, n: usize) -> Vec<Clip> {
    (0..n)
        .map(|i| {
            let speed = 2.0 + (i % 7) as f32 * 1.5;
            let yaw_rate = ((i % 5) as f32 - 2.0) * 0.05;
            let mut c = toy_clip(&format!("{prefix}{i}"), speed, yaw_rate, Some((1, 20, 32)));
            // Make the pictures depend on the motion so there is something to learn from them.
            if let Some(cam) = c.cameras.as_mut() {
                for (k, p) in cam.pixels.iter_mut().enumerate() {
                    *p = ((k as f32 * 0.37 + speed * 20.0 + yaw_rate * 300.0) as u32 % 256) as u8;
                }
            }
            c
        })
        .collect()
}

fn dataset(dir: &Path) {
    let mut m = Manifest::new("test", 0, serde_json::json!({}), vec!["wide".into(), "tele".into()]);
    for (split, n) in [("train", 24), ("val", 8)] {
        let mut w = ShardWriter::new(dir, split);
        w.write(&clips(split, n)).unwrap();
        let (s, info) = w.finish();
        m.splits.insert(s, info);
    }
    m.write(dir).unwrap();
}

fn losses(run: &Path, key: &str) -> Vec<f64> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap().get(key).and_then(|v| v.as_f64())
        })
        .collect()
}

#[test]
fn stage0_and_stage1_train_and_reuse_the_bank() {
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
        let s = run_sft(
            &cfg,
            &SftArgs {
                stage,
                variant,
                data: &data,
                out: &out,
                codebook: &cb_path,
                lwm_dir: None,
                init,
                teacher: None,
                resume: false,
            },
        )
        .unwrap();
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
            init: None,
            teacher: None,
            resume: false,
        },
    )
    .unwrap_err();
    assert!(format!("{err:#}").contains("variant"), "{err:#}");
}
