//! Parity with HF transformers (fixtures from `scripts/hf_parity.py`), cache semantics,
//! gradient coverage and a small overfit run.
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{Optimizer, VarMap};

use super::decoder::{cross_entropy, Decoder};
use super::vit::Vit;
use super::*;
use crate::config::Dinov2Config;
use crate::config::Qwen3Config;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/hf")
}

fn io(name: &str) -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load(fixtures().join(name), &Device::Cpu).unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

fn ids_of(io: &std::collections::HashMap<String, Tensor>) -> Tensor {
    io["input_ids"].to_dtype(DType::U32).unwrap()
}

#[test]
fn qwen3_matches_transformers() {
    let (dec, _) = hf::load_decoder(&fixtures().join("qwen3_tiny"), &Device::Cpu).unwrap();
    let io = io("qwen3_tiny_io.safetensors");
    let h = dec.forward_ids(&ids_of(&io), 0, None).unwrap();
    assert!(
        max_diff(&h, &io["last_hidden_state"]) <= 1e-4,
        "hidden {}",
        max_diff(&h, &io["last_hidden_state"])
    );
    let l = dec.logits(&h).unwrap();
    assert!(max_diff(&l, &io["logits"]) <= 1e-4, "logits {}", max_diff(&l, &io["logits"]));
}

#[test]
fn qwen3_incremental_decoding_matches_full_forward() {
    let (dec, _) = hf::load_decoder(&fixtures().join("qwen3_tiny"), &Device::Cpu).unwrap();
    let io = io("qwen3_tiny_io.safetensors");
    let ids = ids_of(&io);
    let want = &io["logits"];
    let t = ids.dim(1).unwrap();
    // Small capacity: the cache must grow on the way.
    let mut cache = dec.new_cache(2, 4).unwrap();
    let mut got = vec![dec
        .logits(&dec.forward_ids(&ids.narrow(1, 0, 6).unwrap(), 0, Some(&mut cache)).unwrap())
        .unwrap()];
    for i in 6..t {
        let h = dec.forward_ids(&ids.narrow(1, i, 1).unwrap(), i, Some(&mut cache)).unwrap();
        got.push(dec.logits(&h).unwrap());
    }
    let got = Tensor::cat(&got, 1).unwrap();
    assert!(max_diff(&got, want) <= 1e-4, "incremental vs HF full {}", max_diff(&got, want));

    // Rollback: truncate to 8, re-feed positions 8.. and get the same logits.
    cache.truncate(8).unwrap();
    let h = dec.forward_ids(&ids.narrow(1, 8, t - 8).unwrap(), 8, Some(&mut cache)).unwrap();
    let l = dec.logits(&h).unwrap();
    assert!(max_diff(&l, &want.narrow(1, 8, t - 8).unwrap()) <= 1e-4);
    assert!(dec.forward_ids(&ids.narrow(1, 0, 1).unwrap(), 3, Some(&mut cache)).is_err(), "offset ≠ len");
}

#[test]
fn forked_cache_continues_each_row_like_a_fresh_prefill() {
    let (dec, _) = hf::load_decoder(&fixtures().join("qwen3_tiny"), &Device::Cpu).unwrap();
    let io = io("qwen3_tiny_io.safetensors");
    let ids = ids_of(&io);
    // Prefill both rows' first 5 tokens once, fork each into 3 branches.
    let mut cache = dec.new_cache(2, 16).unwrap();
    dec.forward_ids(&ids.narrow(1, 0, 5).unwrap(), 0, Some(&mut cache)).unwrap();
    let mut forked = cache.fork(3).unwrap();
    assert_eq!((forked.batch(), forked.len()), (6, 5));
    // Branch j of row r continues with row (r + j) % 2's token 5: different continuations.
    let idx: Vec<u32> = (0..6).map(|k| ((k / 3 + k % 3) % 2) as u32).collect();
    let rows = Tensor::new(idx.as_slice(), &Device::Cpu).unwrap();
    let next = ids.narrow(1, 5, 1).unwrap().contiguous().unwrap().index_select(&rows, 0).unwrap();
    let h = dec.forward_ids(&next, 5, Some(&mut forked)).unwrap();
    for k in 0..6 {
        let r = k / 3;
        let seq = Tensor::cat(
            &[ids.narrow(0, r, 1).unwrap().narrow(1, 0, 5).unwrap(), next.narrow(0, k, 1).unwrap()],
            1,
        )
        .unwrap();
        let full = dec.forward_ids(&seq, 0, None).unwrap().narrow(1, 5, 1).unwrap();
        assert!(max_diff(&h.narrow(0, k, 1).unwrap(), &full) <= 1e-5, "branch {k}");
    }
    let sel = forked.select(&[5, 0]).unwrap();
    assert_eq!((sel.batch(), sel.len()), (2, 6));
    assert!(forked.select(&[6]).is_err());
}

#[test]
fn dinov2_matches_transformers_including_resampled_positions() {
    let (vit, _) = hf::load_vit(&fixtures().join("dinov2_tiny"), &Device::Cpu).unwrap();
    let io = io("dinov2_tiny_io.safetensors");
    for key in ["", "_wide", "_small"] {
        let out = vit.forward(&io[&format!("pixel_values{key}")]).unwrap();
        let want = &io[&format!("last_hidden_state{key}")];
        assert!(max_diff(&out, want) <= 1e-4, "{key}: {}", max_diff(&out, want));
    }
}

#[test]
fn rope_theta_is_read_in_both_config_forms() {
    let base = r#"{"vocab_size":8,"hidden_size":8,"intermediate_size":8,"num_hidden_layers":1,
        "num_attention_heads":2,"num_key_value_heads":1"#;
    let old: Qwen3Config = serde_json::from_str(&format!("{base},\"rope_theta\":1000000.0}}")).unwrap();
    let new: Qwen3Config = serde_json::from_str(&format!(
        "{base},\"rope_parameters\":{{\"rope_theta\":500.0,\"rope_type\":\"default\"}}}}"
    ))
    .unwrap();
    assert_eq!(old.rope_theta(), 1e6);
    assert_eq!(new.rope_theta(), 500.0);
}

pub(crate) fn tiny_decoder_cfg() -> Qwen3Config {
    serde_json::from_value(serde_json::json!({
        "vocab_size": 40, "hidden_size": 32, "intermediate_size": 48, "num_hidden_layers": 2,
        "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 8,
        "max_position_embeddings": 64, "rope_theta": 10000.0, "tie_word_embeddings": false
    }))
    .unwrap()
}

pub(crate) fn tiny_vit_cfg() -> Dinov2Config {
    serde_json::from_value(serde_json::json!({
        "hidden_size": 24, "num_hidden_layers": 2, "num_attention_heads": 2, "mlp_ratio": 2,
        "image_size": 16, "patch_size": 4, "num_register_tokens": 1
    }))
    .unwrap()
}

#[test]
fn save_and_reload_gives_identical_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_decoder_cfg();
    let vm = VarMap::new();
    let dec = Decoder::new(&cfg, crate::nn::params::seeded_varbuilder(&vm, 7, &Device::Cpu)).unwrap();
    hf::save_decoder(dir.path(), &cfg, &vm).unwrap();
    let (dec2, _) = hf::load_decoder(dir.path(), &Device::Cpu).unwrap();
    let ids = Tensor::new(&[[1u32, 5, 7, 2]], &Device::Cpu).unwrap();
    let a = dec.forward_ids(&ids, 0, None).unwrap();
    assert_eq!(max_diff(&a, &dec2.forward_ids(&ids, 0, None).unwrap()), 0.0);
    // Same seed ⇒ same initialisation, regardless of construction order.
    let vm3 = VarMap::new();
    let dec3 = Decoder::new(&cfg, crate::nn::params::seeded_varbuilder(&vm3, 7, &Device::Cpu)).unwrap();
    assert_eq!(max_diff(&a, &dec3.forward_ids(&ids, 0, None).unwrap()), 0.0);
    assert_eq!(cfg.num_parameters(), vm.all_vars().iter().map(|v| v.elem_count()).sum::<usize>());
    let vcfg = tiny_vit_cfg();
    let vm = VarMap::new();
    Vit::new(&vcfg, crate::nn::params::seeded_varbuilder(&vm, 1, &Device::Cpu)).unwrap();
    assert_eq!(vcfg.num_parameters(), vm.all_vars().iter().map(|v| v.elem_count()).sum::<usize>());
}

/// A tiny VLA-like model: ViT tokens → linear adapter → decoder prefix, then token ids.
struct Tiny {
    vit: Vit,
    adapter: crate::nn::Linear,
    dec: Decoder,
}

impl Tiny {
    fn new(vm: &VarMap, seed: u64) -> Self {
        let vb = crate::nn::params::seeded_varbuilder(vm, seed, &Device::Cpu);
        let vit = Vit::new(&tiny_vit_cfg(), vb.pp("vit")).unwrap();
        let adapter = crate::nn::Linear::new(vb.pp("adapter"), 24, 32, true, 0.1).unwrap();
        let dec = Decoder::new(&tiny_decoder_cfg(), vb.pp("decoder")).unwrap();
        Self { vit, adapter, dec }
    }

    /// Next-token loss over the id part of [image tokens, ids].
    fn loss(&self, px: &Tensor, ids: &Tensor) -> Tensor {
        let img = self.adapter.forward(&self.vit.forward(px).unwrap()).unwrap();
        let n_img = img.dim(1).unwrap();
        let x = Tensor::cat(&[img, self.dec.embed(ids).unwrap()], 1).unwrap();
        let h = self.dec.forward_embeds(&x, 0, None).unwrap();
        let t = ids.dim(1).unwrap();
        // Hidden at image-last .. second-to-last id predicts ids[0..t].
        let logits = self.dec.logits(&h.narrow(1, n_img - 1, t).unwrap()).unwrap();
        let v = logits.dim(D::Minus1).unwrap();
        cross_entropy(&logits.reshape(((), v)).unwrap(), &ids.flatten_all().unwrap()).unwrap()
    }
}

fn batch() -> (Tensor, Tensor) {
    let px = (Tensor::arange(0f32, 4.0 * 3.0 * 16.0 * 20.0, &Device::Cpu).unwrap() * 0.37)
        .unwrap()
        .sin()
        .unwrap()
        .reshape((4, 3, 16, 20))
        .unwrap();
    let ids: Vec<u32> = (0..4 * 6).map(|i| ((i * 7 + i / 6) % 40) as u32).collect();
    (px, Tensor::from_vec(ids, (4, 6), &Device::Cpu).unwrap())
}

#[test]
fn every_parameter_of_vit_and_decoder_gets_a_gradient() {
    let vm = VarMap::new();
    let m = Tiny::new(&vm, 3);
    let (px, ids) = batch();
    let grads = m.loss(&px, &ids).backward().unwrap();
    let vars = crate::nn::params::sorted_params(&vm);
    assert!(vars.len() > 40, "{} vars", vars.len());
    for (name, v) in vars {
        let g = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient"));
        let n = g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(n > 0.0 && n.is_finite(), "{name}: gradient norm {n}");
    }
}

#[test]
fn tiny_vit_plus_decoder_overfits_a_batch() {
    let vm = VarMap::new();
    let m = Tiny::new(&vm, 5);
    let (px, ids) = batch();
    let vars: Vec<candle_core::Var> =
        crate::nn::params::sorted_params(&vm).into_iter().map(|(_, v)| v).collect();
    let mut opt = candle_nn::AdamW::new(
        vars,
        candle_nn::ParamsAdamW { lr: 1e-2, weight_decay: 0.0, ..Default::default() },
    )
    .unwrap();
    let first = m.loss(&px, &ids).to_scalar::<f32>().unwrap();
    let mut last = first;
    for _ in 0..60 {
        let loss = m.loss(&px, &ids);
        last = loss.to_scalar::<f32>().unwrap();
        opt.backward_step(&loss).unwrap();
    }
    assert!(first > 3.0, "initial loss {first} should be near ln(40)");
    assert!(last < 0.05, "loss went {first} → {last}");
}

#[test]
fn generation_is_seeded_and_greedy_matches_argmax() {
    let vm = VarMap::new();
    let dec = Decoder::new(&tiny_decoder_cfg(), crate::nn::params::seeded_varbuilder(&vm, 11, &Device::Cpu))
        .unwrap();
    let prompt = Tensor::new(&[[1u32, 2, 3], [4, 5, 6]], &Device::Cpu).unwrap();
    let (g, _) = dec.generate(&prompt, 5, &mut sampling::Sampler::greedy()).unwrap();
    // Greedy continuation equals repeated argmax over full forwards.
    let mut seq = prompt.to_vec2::<u32>().unwrap();
    for _ in 0..5 {
        let t = Tensor::new(seq.clone(), &Device::Cpu).unwrap();
        let l = dec.logits(&dec.forward_ids(&t, 0, None).unwrap()).unwrap();
        let last = l.narrow(1, seq[0].len() - 1, 1).unwrap().squeeze(1).unwrap().argmax(D::Minus1).unwrap();
        for (r, v) in last.to_vec1::<u32>().unwrap().into_iter().enumerate() {
            seq[r].push(v);
        }
    }
    for r in 0..2 {
        assert_eq!(g[r], seq[r][3..].to_vec());
    }
    let run = |seed| {
        let mut s = sampling::Sampler::new(0.8, 0.9, crate::rng::rng_for(seed, "gen", 0));
        dec.generate(&prompt, 6, &mut s).unwrap()
    };
    assert_eq!(run(1), run(1));
}

#[test]
fn weights_run_writes_transformers_matching_outputs_and_names_bad_inputs() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("out.safetensors");
    let dir = fixtures().join("qwen3_tiny");
    let inputs = fixtures().join("qwen3_tiny_io.safetensors");
    let shapes = hf::run_inputs(&dir, &inputs, &out, &Device::Cpu).unwrap();
    assert_eq!(shapes[1], ("logits".to_string(), vec![2, 11, 64]));
    let got = candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
    assert!(max_diff(&got["logits"], &io("qwen3_tiny_io.safetensors")["logits"]) <= 1e-4);
    // A DINOv2 directory wants pixel_values: the error names the file and the key.
    let msg = format!(
        "{:#}",
        hf::run_inputs(&fixtures().join("dinov2_tiny"), &inputs, &out, &Device::Cpu).unwrap_err()
    );
    assert!(msg.contains("pixel_values") && msg.contains("qwen3_tiny_io"), "{msg}");
    let report = hf::inspect(&dir, &Device::Cpu).unwrap();
    assert!(report.contains("qwen3 decoder") && report.contains("parameters: "), "{report}");
}

#[test]
fn weights_init_builds_runs_and_saves_loadable_hf_dirs() {
    let cfg = crate::config::Config::load(
        Some(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.toml")),
        &["model.decoder.num_hidden_layers=1".into(), "model.vit.num_hidden_layers=1".into()],
    )
    .unwrap();
    let d = tempfile::tempdir().unwrap();
    let report = hf::init_report(&cfg, true, Some(d.path())).unwrap();
    assert!(report.contains("last logits finite: true"), "{report}");
    assert!(matches!(hf::load_any(&d.path().join("vit"), &Device::Cpu).unwrap(), hf::HfModel::Vit(..)));
    assert!(matches!(
        hf::load_any(&d.path().join("decoder"), &Device::Cpu).unwrap(),
        hf::HfModel::Decoder(..)
    ));
}

#[test]
fn paper_config_has_qwen3_0_6b_and_dinov2_small_shapes() {
    let cfg = crate::config::Config::load(
        Some(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/paper.toml")),
        &[],
    )
    .unwrap();
    // Published sizes: Qwen3-0.6B 0.60 B (0.44 B non-embedding); dinov2-small 22.06 M w/o mask token.
    assert_eq!(cfg.model.decoder.num_parameters(), 596_049_920);
    assert_eq!(cfg.model.decoder.num_parameters() - 151_936 * 1024, 440_467_456);
    assert_eq!(cfg.model.vit.num_parameters(), 22_056_192);
}
