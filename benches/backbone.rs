//! Backbone speed: matmul peak, decoder training step (fwd + bwd + AdamW) and KV-cache
//! generation, on a small Qwen3-style decoder — 4 layers, hidden 192, 4 q / 2 kv heads (head 48),
//! MLP 512, vocab 1152, tied embeddings. Training batch: 16 × 384 tokens = 256 input embeddings
//! + 128 ids, next-token cross-entropy on the 128 id positions. Generation: 64-token prompt,
//! 200 new tokens, greedy, batch 1 and 8. `scripts/torch_bench.py` measures the same in PyTorch.
//!
//! cargo bench --bench backbone [-- --quick] [--train-only]
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use lcdrive::config::Qwen3Config;
use lcdrive::model::decoder::{cross_entropy, Decoder};
use lcdrive::model::sampling::Sampler;
use lcdrive::nn::params::{seeded_varbuilder, sorted_params};
use lcdrive::train::optim::{AdamW, AdamWConfig};

const B: usize = 16;
const N_EMB: usize = 256;
const N_IDS: usize = 128;

fn cfg() -> Qwen3Config {
    serde_json::from_value(serde_json::json!({
        "vocab_size": 1152, "hidden_size": 192, "intermediate_size": 512, "num_hidden_layers": 4,
        "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 48,
        "max_position_embeddings": 1024, "rope_theta": 10000.0, "tie_word_embeddings": true
    }))
    .unwrap()
}

/// Forward FLOPs of one training batch (matmuls + causal attention + head on id positions).
fn train_flops(c: &Qwen3Config) -> f64 {
    let (d, hd, t) = (c.hidden_size as f64, c.head_dim() as f64, (N_EMB + N_IDS) as f64);
    let (q, kv, i) =
        ((c.num_attention_heads as f64) * hd, c.num_key_value_heads as f64 * hd, c.intermediate_size as f64);
    let per_tok = d * (q + 2.0 * kv) + q * d + 3.0 * d * i;
    let attn = c.num_attention_heads as f64 * t * (t + 1.0) / 2.0 * hd * 2.0;
    let layers = c.num_hidden_layers as f64;
    2.0 * (B as f64 * (t * per_tok * layers + attn * layers) + (B * N_IDS) as f64 * d * c.vocab_size as f64)
}

/// CPU seconds used by the whole process (all threads): on the shared machine this moves less
/// than wall time when other jobs take the cores.
fn cpu_seconds() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    lcdrive::nn::keep_freed_memory();
    let quick = std::env::args().any(|a| a == "--quick");
    let reps = if quick { 2 } else { 5 };
    let dev = Device::Cpu;

    // Matmul peak: 1024³ f32, as candle runs it.
    let a = Tensor::randn(0f32, 1.0, (1024, 1024), &dev)?;
    let b = Tensor::randn(0f32, 1.0, (1024, 1024), &dev)?;
    a.matmul(&b)?;
    let mut ts = vec![];
    for _ in 0..reps * 2 {
        let t = Instant::now();
        a.matmul(&b)?;
        ts.push(t.elapsed().as_secs_f64());
    }
    let peak = 2.0 * 1024f64.powi(3) / median(ts) / 1e9;
    println!("matmul 1024^3 f32: {peak:.0} GFLOP/s");

    let c = cfg();
    let vm = VarMap::new();
    let dec = Decoder::new(&c, seeded_varbuilder(&vm, 0, &dev))?;
    let mut opt = AdamW::new(sorted_params(&vm), AdamWConfig::default())?;
    let emb = Tensor::randn(0f32, 1.0, (B, N_EMB, c.hidden_size), &dev)?;
    let ids: Vec<u32> = (0..B * N_IDS).map(|i| ((i * 7919) % c.vocab_size) as u32).collect();
    let ids = Tensor::from_vec(ids, (B, N_IDS), &dev)?;
    let targets = ids.flatten_all()?;
    let mut step = || -> anyhow::Result<(f64, f64, f64, f64)> {
        let c0 = cpu_seconds();
        let t0 = Instant::now();
        let x = Tensor::cat(&[emb.clone(), dec.embed(&ids)?], 1)?;
        let h = dec.forward_embeds(&x, 0, None)?;
        let logits = dec.logits(&h.narrow(1, N_EMB - 1, N_IDS)?)?;
        let loss = cross_entropy(&logits.reshape((B * N_IDS, c.vocab_size))?, &targets)?;
        loss.to_scalar::<f32>()?;
        let t1 = Instant::now();
        let grads = loss.backward()?;
        let t2 = Instant::now();
        opt.step(&grads, 1e-4, 1.0)?;
        let (f, b) = (t1.duration_since(t0).as_secs_f64(), t2.duration_since(t1).as_secs_f64());
        Ok((f, b, t2.elapsed().as_secs_f64(), cpu_seconds() - c0))
    };
    step()?;
    let (mut fw, mut bw, mut ad, mut tot, mut cpu) = (vec![], vec![], vec![], vec![], vec![]);
    for _ in 0..reps {
        let (f, b, a, c) = step()?;
        fw.push(f);
        bw.push(b);
        ad.push(a);
        tot.push(f + b + a);
        cpu.push(c);
    }
    let (fw, bw, ad, tot, cpu) = (median(fw), median(bw), median(ad), median(tot), median(cpu));
    let gf = 3.0 * train_flops(&c) / tot / 1e9;
    println!(
        "train step (B {B} x {} tok, fwd+bwd+AdamW): {tot:.3} s (forward {fw:.3} s, backward {bw:.3} s, AdamW {ad:.3} s; process CPU {cpu:.3} s); {gf:.0} GFLOP/s = {:.0}% of matmul peak",
        N_EMB + N_IDS,
        100.0 * gf / peak
    );

    if std::env::args().any(|a| a == "--train-only") {
        return Ok(());
    }
    for &bs in &[1usize, 8] {
        let prompt: Vec<u32> = (0..bs * 64).map(|i| ((i * 31) % c.vocab_size) as u32).collect();
        let prompt = Tensor::from_vec(prompt, (bs, 64), &dev)?;
        dec.generate(&prompt, 8, &mut Sampler::greedy())?;
        let mut ts = vec![];
        for _ in 0..reps.min(3) {
            let t = Instant::now();
            let (toks, _) = dec.generate(&prompt, 200, &mut Sampler::greedy())?;
            assert_eq!(toks[0].len(), 200);
            ts.push(t.elapsed().as_secs_f64());
        }
        let t = median(ts);
        println!(
            "generate batch {bs} (64 prompt + 200 new, KV cache): {:.0} tok/s ({t:.3} s)",
            (bs * 200) as f64 / t
        );
    }
    let _ = DType::F32;
    Ok(())
}
