//! GRPO: advantages, rewards, gradients reaching every trained parameter, the KL term, and a
//! policy that learns a rewarded code.
use super::*;
use crate::codebook::decode_with;
use crate::config::Config;
use crate::config::LwmSource;
use crate::config::RunConfig;
use crate::geometry::{ade, integrate, Pose2};
use crate::model::generate::tests::{tiny, Tiny};
use crate::model::sampling::Sampler;
use crate::model::sequence::{TokenRef, Variant};
use crate::nn::params::Params;
use crate::train::runner::Runner;
use candle_core::DType;
use candle_core::{Device, Tensor};

fn val_sampling() -> ValSampling {
    ValSampling { temperature: 1.0, top_p: 1.0, samples: 4, seed: 9, chunk: 2 }
}

fn cfg(group: usize) -> GrpoConfig {
    GrpoConfig { group, completions_per_update: group * 2, ..GrpoConfig::default() }
}

fn grpo<'a>(t: &'a Tiny, variant: Variant, c: GrpoConfig) -> Grpo<'a, LatentPolicy<'a>> {
    let policy = LatentPolicy::new(&t.vla, variant, Some(&t.lwm), None, &t.deltas, &c).unwrap();
    Grpo::new(policy, &t.deltas, &t.clips, &t.clips, c, val_sampling())
}

/// The VLA's parameters (the tiny fixture's varmap also holds the frozen LWM).
fn vla_params(t: &Tiny) -> Params {
    crate::nn::params::sorted_params(&t.varmap)
        .into_iter()
        .filter(|(n, _)| !n.starts_with(crate::lwm::PREFIX))
        .collect()
}

#[test]
fn advantages_are_centred_per_group() {
    let r = [1.0, 2.0, 3.0, 6.0, -4.0, -4.0, -4.0, -4.0, 0.5, 0.0, 0.2, 0.1];
    let a = group_advantages(&r, 4, false);
    assert_eq!(a[..4], [-2.0, -1.0, 0.0, 3.0]);
    for g in a.chunks(4) {
        assert!(g.iter().sum::<f64>().abs() < 1e-12, "{g:?}");
    }
    // A group with equal rewards carries no signal, with or without std division.
    assert!(a[4..8].iter().all(|x| *x == 0.0));
    let s = group_advantages(&r, 4, true);
    assert!(s[4..8].iter().all(|x| *x == 0.0));
    for g in s.chunks(4).filter(|g| g[0] != 0.0) {
        let var = g.iter().map(|x| x * x).sum::<f64>() / 4.0;
        assert!((var - 1.0).abs() < 1e-4 && g.iter().sum::<f64>().abs() < 1e-9, "{g:?}");
    }
}

#[test]
fn reward_is_minus_ade_of_the_decoded_codes() {
    let d = [Pose2::IDENTITY, Pose2::new(1.0, 0.0, 0.0)];
    let pred = decode_with(&d, &Pose2::IDENTITY, &[1, 1, 0]).unwrap();
    assert_eq!(pred.iter().map(|p| p.x).collect::<Vec<_>>(), [1.0, 2.0, 2.0]);
    let gt = [Pose2::new(1.0, 0.0, 0.0), Pose2::new(2.0, 0.0, 0.0), Pose2::new(3.0, 4.0, 0.0)];
    // Errors 0, 0, √(1 + 16).
    assert!((ade(&pred, &gt) - 17f64.sqrt() / 3.0).abs() < 1e-12);
    let msg = format!("{:#}", decode_with(&d, &Pose2::IDENTITY, &[2]).unwrap_err());
    assert!(msg.contains("code 2") && msg.contains("k = 2"), "{msg}");
}

/// The loss reaches the hidden state at every proposal and final position and every VLA
/// parameter except f_phi: LWM positions hold fixed rollout vectors and carry no term.
#[test]
fn lwm_positions_are_masked_and_every_other_parameter_learns() {
    let t = tiny();
    for source in [LwmSource::Pred, LwmSource::Gt] {
        let g = grpo(&t, Variant::Latent, GrpoConfig { lwm: source, ..cfg(4) });
        let clips: Vec<&Clip> = t.clips.iter().collect();
        let mut sampler = Sampler::new(1.0, 1.0, crate::rng::rng_for(4, "t", 0));
        let rs = g.rollout(&clips, 4, &mut sampler).unwrap();
        let rewards = g.rewards(&clips, &rs).unwrap();
        let adv = group_advantages(&rewards, 4, false);
        assert!(adv.iter().all(|a| *a != 0.0), "{adv:?}");
        let d = t.vla.d_model();
        let probe = candle_core::Var::zeros(
            (rs.len(), g.policy.tokens_per_completion(), d),
            DType::F32,
            &Device::Cpu,
        )
        .unwrap();
        let out = g.policy.learn_probed(&g.cfg, &clips, &rs, &adv, Some(probe.as_tensor())).unwrap();
        // Teacher forcing re-scores exactly what the rollout sampled.
        assert!(out.metrics["logp_mismatch"] < 1e-4, "{:?}", out.metrics);
        let grads = out.loss.backward().unwrap();
        let nonzero = |t: &Tensor| t.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0;
        let gh = grads.get(probe.as_tensor()).expect("the probe is in the graph");
        let per_pos: Vec<Vec<f32>> = gh.abs().unwrap().sum(2).unwrap().to_vec2().unwrap();
        for (row, v) in per_pos.iter().enumerate() {
            for (pi, (_, k)) in g.policy.layout.predictions.iter().enumerate() {
                assert!(v[pi] > 0.0, "{source:?} row {row}: no gradient at {k:?}");
            }
        }
        assert!(g.policy.layout.predictions.iter().any(|(_, k)| matches!(k, TokenRef::Proposal { .. })));
        let lwm_pred = out.lwm_pred.as_ref().expect("latent layout has LWM heads");
        assert!(grads.get(lwm_pred).is_none(), "{source:?}: the loss used f_phi's outputs");
        let mut missing = Vec::new();
        for (name, v) in crate::nn::params::sorted_params(&t.varmap) {
            let got = grads.get(v.as_tensor()).is_some_and(nonzero);
            let frozen = name.starts_with(crate::lwm::PREFIX) || name.starts_with("vla.lwm_head");
            if got == frozen {
                missing.push(name);
            }
        }
        assert!(missing.is_empty(), "{source:?}: wrong gradient presence on {missing:?}");
    }
}

#[test]
fn kl_is_zero_against_itself_and_positive_against_another_model() {
    let t = tiny();
    let other = tiny();
    // Perturb one matrix of the reference.
    let (_, v) = crate::nn::params::sorted_params(&other.varmap)
        .into_iter()
        .find(|(n, _)| n.starts_with("decoder.lm_head"))
        .unwrap();
    v.set(&(v.as_tensor() * 3.0).unwrap()).unwrap();
    let clips: Vec<&Clip> = t.clips.iter().collect();
    let c = GrpoConfig { kl_coef: 0.5, ..cfg(2) };
    let mk = |r: &'static str| {
        let reference = if r == "self" { &t.vla } else { &other.vla };
        let policy = LatentPolicy::new(&t.vla, Variant::None, None, Some(reference), &t.deltas, &c).unwrap();
        Grpo::new(policy, &t.deltas, &t.clips, &t.clips, c.clone(), val_sampling())
    };
    let g = mk("self");
    let rs = g.rollout(&clips, 2, &mut Sampler::new(1.0, 1.0, crate::rng::rng_for(2, "t", 0))).unwrap();
    let adv = [0.5, -0.5, 1.0, -1.0];
    let plain = grpo(&t, Variant::None, cfg(2));
    let plain = plain.policy.learn(&plain.cfg, &clips, &rs, &adv).unwrap();
    let same = g.policy.learn(&g.cfg, &clips, &rs, &adv).unwrap();
    assert!(same.metrics["kl"].abs() < 1e-6, "{:?}", same.metrics);
    let l = |x: &Learned| x.loss.to_scalar::<f32>().unwrap();
    assert!((l(&same) - l(&plain)).abs() < 1e-5);
    let other = mk("other");
    let diff = other.policy.learn(&other.cfg, &clips, &rs, &adv).unwrap();
    assert!(diff.metrics["kl"] > 1e-3, "{:?}", diff.metrics);
    assert!(l(&diff) > l(&plain));
}

/// A toy problem whose optimum is known: every clip's future is 64 steps of one code, so the
/// reward −ADE is maximised by emitting that code everywhere. GRPO must raise the expected
/// reward (estimated with a fixed sample) at each checkpoint, and the code's probability.
#[test]
fn grpo_climbs_a_reward_with_a_known_optimum() {
    let mut t = tiny();
    let best = 10u32;
    let future: Vec<[f32; 3]> = integrate(&Pose2::IDENTITY, &vec![t.deltas[best as usize]; 64])
        .iter()
        .map(|p| [p.x as f32, p.y as f32, p.yaw as f32])
        .collect();
    for c in &mut t.clips {
        c.ego_future = future.clone();
    }
    let params = vla_params(&t);
    let run = RunConfig {
        steps: 24,
        batch: 2,
        accum: 1,
        lr: 3e-3,
        warmup: 0,
        min_lr_ratio: 1.0,
        weight_decay: 0.0,
        grad_clip: 0.0,
        log_every: 1,
        val_every: 0,
        checkpoint_every: 1000,
        keep_checkpoints: 1,
    };
    let dir = tempfile::tempdir().unwrap();
    let mut g = grpo(&t, Variant::None, cfg(8));
    let clips: Vec<&Clip> = t.clips.iter().collect();
    let expected = |g: &Grpo<LatentPolicy>| {
        let mut s = Sampler::new(1.0, 1.0, crate::rng::rng_for(77, "eval", 0));
        let rs = g.rollout(&clips, 32, &mut s).unwrap();
        let r = g.rewards(&clips, &rs).unwrap();
        let hits = rs.iter().flat_map(|r| &r.codes).filter(|&&c| c == best).count();
        (r.iter().sum::<f64>() / r.len() as f64, hits as f64 / (rs.len() * 64) as f64)
    };
    let mut curve = vec![expected(&g)];
    let mut runner = Runner::new(dir.path(), "2", &run, &Config::default(), params, 2, false).unwrap();
    for stop in [8, 16, 24] {
        runner.stop_at = Some(stop);
        runner.run(&mut g).unwrap();
        curve.push(expected(&g));
    }
    println!("expected reward, P(best code): {curve:?}");
    for w in curve.windows(2) {
        assert!(w[1].0 > w[0].0, "expected reward did not rise: {curve:?}");
    }
    assert!(curve[3].1 > 2.0 * curve[0].1, "{curve:?}");
    // The per-step metrics reached metrics.jsonl.
    let text = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    for k in [
        "reward_mean",
        "reward_std",
        "reward_min",
        "reward_max",
        "ade",
        "zero_var_groups",
        "adv_std",
        "logp_final",
        "entropy_final",
        "rollout_s",
        "learn_fwd_s",
    ] {
        assert!(first.get(k).is_some_and(|v| v.is_number()), "metrics.jsonl lacks {k}: {first}");
    }
}

/// Killed mid-run and resumed == uninterrupted, bit for bit (rollout seeds come from the
/// runner's RNG, which the checkpoint restores).
#[test]
fn resume_is_bit_identical() {
    let run = RunConfig {
        steps: 4,
        batch: 1,
        accum: 2,
        lr: 1e-3,
        warmup: 1,
        log_every: 1,
        val_every: 0,
        checkpoint_every: 2,
        keep_checkpoints: 3,
        ..RunConfig::default()
    };
    let config = Config::default();
    let weights = |p: &Params| -> Vec<Vec<f32>> {
        p.iter().map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()).collect()
    };
    let straight = {
        let t = tiny();
        let d = tempfile::tempdir().unwrap();
        let mut g = grpo(&t, Variant::Latent, cfg(2));
        let p = vla_params(&t);
        Runner::new(d.path(), "2", &run, &config, p.clone(), 2, false).unwrap().run(&mut g).unwrap();
        weights(&p)
    };
    let d = tempfile::tempdir().unwrap();
    {
        let t = tiny();
        let mut g = grpo(&t, Variant::Latent, cfg(2));
        let mut r = Runner::new(d.path(), "2", &run, &config, vla_params(&t), 2, false).unwrap();
        r.stop_at = Some(3);
        r.run(&mut g).unwrap();
        // As if killed right after step 3, before its checkpoint.
        std::fs::remove_dir_all(crate::run::checkpoint::checkpoints_dir(d.path()).join("step_0000003"))
            .unwrap();
    }
    let t = tiny();
    let mut g = grpo(&t, Variant::Latent, cfg(2));
    let p = vla_params(&t);
    let mut r = Runner::new(d.path(), "2", &run, &config, p.clone(), 2, true).unwrap();
    assert_eq!(r.step, 2);
    r.run(&mut g).unwrap();
    assert!(weights(&p) == straight, "resumed GRPO differs from the uninterrupted run");
}
