//! Stage-2 (GRPO) throughput on the demo model (configs/demo.toml shapes, seeded init, 1024
//! codes): rollout completions per second (one clip, a group of G = 8 sharing the KV-cached
//! prefix) and the learner step (teacher-forced re-scoring of the 8 completions, forward and
//! backward), for the `none` baseline and for latent CoT (K = 5, B = 2).
//!
//! cargo bench --bench grpo
use std::time::Instant;

use candle_core::Device;
use candle_nn::VarMap;
use lcdrive::config::Config;
use lcdrive::config::VlaConfig;
use lcdrive::data::fixtures::toy_clip;
use lcdrive::geometry::Pose2;
use lcdrive::model::sampling::Sampler;
use lcdrive::model::sequence::Variant;
use lcdrive::model::vla::{Vla, VlaSpec};
use lcdrive::nn::params::seeded_varbuilder;
use lcdrive::train::grpo::{group_advantages, Grpo, LatentPolicy, ValSampling};

fn main() -> anyhow::Result<()> {
    let cfg = Config::load(Some(std::path::Path::new("configs/demo.toml")), &[])?;
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let codes = 1024;
    let spec = VlaSpec {
        vla: VlaConfig::default(),
        decoder: cfg.model.decoder.clone(),
        vit: cfg.model.vit.clone(),
        codes,
        d_lwm: cfg.lwm.d_lwm,
        m: cfg.lwm.queries,
        images_per_clip: 2 * cfg.camera.frames,
        image_hw: (cfg.camera.height, cfg.camera.width),
        text_vocab: 0,
        dtype: cfg.model.dtype.dtype(),
    };
    let vla = Vla::new(&spec, seeded_varbuilder(&varmap, 1, &dev))?;
    let deltas: Vec<Pose2> = (0..codes)
        .map(|i| {
            Pose2::new(
                0.02 * (i % 64) as f64,
                0.005 * (i / 64) as f64 - 0.04,
                0.001 * (i / 64) as f64 - 0.008,
            )
        })
        .collect();
    let clips: Vec<_> = (0..4)
        .map(|i| {
            toy_clip(
                &format!("c{i}"),
                5.0 + i as f32,
                0.02,
                Some((cfg.camera.frames, cfg.camera.height, cfg.camera.width)),
            )
        })
        .collect();
    let val = ValSampling { temperature: 0.6, top_p: 0.98, samples: 6, seed: 0, chunk: 4 };
    let g = cfg.grpo.group;
    println!("demo model, 1 clip × G = {g} completions per call, best of 3 reps");
    for variant in [Variant::None, Variant::Latent] {
        let policy = LatentPolicy::new(&vla, variant, None, None, &deltas, &cfg.grpo)?;
        let grpo = Grpo::new(policy, &deltas, &clips, &clips, cfg.grpo.clone(), val);
        let (mut roll, mut fwd, mut bwd) = (f64::INFINITY, f64::INFINITY, f64::INFINITY);
        for rep in 0..3 {
            let one = [&clips[rep]];
            let mut s = Sampler::new(1.0, 1.0, lcdrive::rng::rng_for(0, "bench", rep as u64));
            let t = Instant::now();
            let rs = grpo.rollout(&one, g, &mut s)?;
            roll = roll.min(t.elapsed().as_secs_f64());
            let adv = group_advantages(&grpo.rewards(&one, &rs)?, g, false);
            let t = Instant::now();
            let out = grpo.policy.learn(&grpo.cfg, &one, &rs, &adv)?;
            fwd = fwd.min(t.elapsed().as_secs_f64());
            let t = Instant::now();
            let _grads = out.loss.backward()?;
            bwd = bwd.min(t.elapsed().as_secs_f64());
        }
        println!(
            "{:>6}: {} tokens/seq, {} sampled/completion | rollout {:.3} s = {:.1} completions/s | learn fwd {:.3} s + bwd {:.3} s = {:.3} s per 8 completions",
            variant.name(),
            grpo.policy.layout.len(),
            grpo.policy.tokens_per_completion(),
            roll,
            g as f64 / roll,
            fwd,
            bwd,
            fwd + bwd
        );
    }
    Ok(())
}
