//! The three training stages side by side at the demo's shapes (`configs/demo.toml`: decoder
//! 96 × 2 layers, ViT 64 × 2 at 64×40, 2 cameras × 2 frames, K 5 / B 2, LWM d 32 × 16 agents,
//! 256 codes, Stage 0/1 batch 16, Stage 2 4 clips × G 8), each against the decoder-only training
//! step at the same rows × sequence length: random input embeddings (no graph), the decoder,
//! the lm head at the layout's prediction positions, fused CE, backward, AdamW over the decoder's
//! parameters. A stage step is what `train::runner::Runner` does per step: the objective's loss
//! (batching, input assembly, every forward), backward, gradient clipping + AdamW.
//!
//! Data: a few dozen clips synthesised in-process (`world::synth::synth_clip`), a codebook fitted
//! on them, a seeded model; the Stage-1 proposal bank is the clips' GT codes, shifted per branch
//! (cost does not depend on the values). Weights do not matter either: every layout has a fixed
//! token count.
//!
//! cargo bench --bench stages [-- --reps N] [--breakdown] [--busy] [--only stage0|stage1|stage2|decoder|vit|targets --steps N]
//!
//! `--breakdown` also times each component in isolation at Stage 0/1's shapes (forward and
//! forward + backward, process CPU time); `--only` loops one
//! stage's step, or one component's forward + backward (`vit`, `targets`), for `perf record`
//! (`scripts/perf_stages.py` buckets the samples). BENCHMARKS.md "Training-pipeline profile".
//! `--busy` keeps the other core busy while it measures, as the main job does (two training
//! processes side by side): a child process loops Stage-0 steps until the bench ends.
use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::Result;
use candle_core::{Device, Tensor, Var, D};
use lcdrive::codebook::{training_deltas, Codebook};
use lcdrive::config::Config;
use lcdrive::data::clip::{Clip, Scenario};
use lcdrive::data::loader::BatchSampler;
use lcdrive::geometry::Pose2;
use lcdrive::lwm::features::{history_window, Window, WindowBatch};
use lcdrive::lwm::targets::{block_windows, BlockRequest};
use lcdrive::model::inputs::{ego_batch, image_batch};
use lcdrive::model::sequence::{Layout, LwmRef, Variant, BLOCK};
use lcdrive::nn::params::{sorted_params, Params};
use lcdrive::rng::Rng;
use lcdrive::run::{build, spec, Model};
use lcdrive::train::grpo::{Grpo, LatentPolicy, ValSampling};
use lcdrive::train::optim::{AdamW, AdamWConfig};
use lcdrive::train::runner::Objective;
use lcdrive::train::sft::{gt_codes, Sft, Stage1Opts};

const CLIPS: usize = 48;

fn cpu_seconds() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn arg<T: std::str::FromStr>(name: &str) -> Option<T> {
    let a: Vec<String> = std::env::args().collect();
    a.iter().position(|x| x == name).and_then(|i| a.get(i + 1)).and_then(|v| v.parse().ok())
}

/// One step's parts (seconds): the objective's loss (everything before backward), backward,
/// clip + AdamW, and the process CPU time of the step.
#[derive(Clone, Copy, Default)]
struct StepTimes {
    loss: f64,
    backward: f64,
    opt: f64,
    cpu: f64,
    /// Process CPU time of the loss (forward) and of backward.
    cpu_loss: f64,
    cpu_bwd: f64,
    /// Stage 2 only: the rollout inside `loss`.
    rollout: f64,
}

impl StepTimes {
    fn total(&self) -> f64 {
        self.loss + self.backward + self.opt
    }
}

fn median_times(ts: &[StepTimes]) -> StepTimes {
    let m = |f: fn(&StepTimes) -> f64| median(ts.iter().map(f).collect());
    StepTimes {
        loss: m(|t| t.loss),
        backward: m(|t| t.backward),
        opt: m(|t| t.opt),
        cpu: m(|t| t.cpu),
        cpu_loss: m(|t| t.cpu_loss),
        cpu_bwd: m(|t| t.cpu_bwd),
        rollout: m(|t| t.rollout),
    }
}

/// What `Runner::run` does for one step with `accum` 1.
fn runner_step(
    obj: &mut dyn Objective,
    opt: &mut AdamW,
    batches: &mut BatchSampler,
    rng: &mut Rng,
) -> Result<StepTimes> {
    let c0 = cpu_seconds();
    let t0 = Instant::now();
    let batch = batches.next_batch();
    let (loss, m) = obj.loss(&batch, rng)?;
    let lv = loss.to_scalar::<f32>()?;
    anyhow::ensure!(lv.is_finite(), "loss {lv}");
    let loss = (loss / 1.0)?;
    let (t1, c1) = (Instant::now(), cpu_seconds());
    let g = loss.backward()?;
    let (t2, c2) = (Instant::now(), cpu_seconds());
    opt.clip_and_step(&g, 1e-4, Some(1.0))?;
    let t3 = Instant::now();
    Ok(StepTimes {
        loss: (t1 - t0).as_secs_f64(),
        backward: (t2 - t1).as_secs_f64(),
        opt: (t3 - t2).as_secs_f64(),
        cpu: cpu_seconds() - c0,
        cpu_loss: c1 - c0,
        cpu_bwd: c2 - c1,
        rollout: m.get("rollout_s").copied().unwrap_or(0.0),
    })
}

/// The decoder-only training step at `rows` × `layout.len()`, CE at `layout.predictions`.
struct DecoderOnly<'a> {
    model: &'a Model,
    emb: Tensor,
    pos: Tensor,
    targets: Tensor,
    opt: AdamW,
}

impl<'a> DecoderOnly<'a> {
    fn new(model: &'a Model, rows: usize, layout: &Layout, dev: &Device) -> Result<Self> {
        let d = model.vla.d_model();
        let emb = (Tensor::randn(0f32, 1.0, (rows, layout.len(), d), dev)? * 0.02)?;
        let pos: Vec<u32> = layout.predictions.iter().map(|(p, _)| *p as u32).collect();
        let p = pos.len();
        let codes = model.vla.spec.codes;
        let targets: Vec<u32> = (0..rows * p).map(|i| ((i * 7919) % codes) as u32).collect();
        let params: Params =
            sorted_params(&model.varmap).into_iter().filter(|(n, _)| n.starts_with("decoder.")).collect();
        Ok(Self {
            model,
            emb,
            pos: Tensor::new(pos, dev)?,
            targets: Tensor::new(targets, dev)?,
            opt: AdamW::new(params, AdamWConfig::default())?,
        })
    }

    fn step(&mut self) -> Result<StepTimes> {
        let vla = &self.model.vla;
        let c0 = cpu_seconds();
        let t0 = Instant::now();
        let h = vla.decoder.forward_embeds(&self.emb, 0, None)?;
        let logits = vla.action_logits(&h.index_select(&self.pos, 1)?)?;
        let (r, p, k) = logits.dims3()?;
        let loss = lcdrive::nn::cross_entropy(&logits.reshape((r * p, k))?, &self.targets)?;
        loss.to_scalar::<f32>()?;
        let (t1, c1) = (Instant::now(), cpu_seconds());
        let g = loss.backward()?;
        let (t2, c2) = (Instant::now(), cpu_seconds());
        self.opt.clip_and_step(&g, 1e-4, Some(1.0))?;
        let t3 = Instant::now();
        Ok(StepTimes {
            loss: (t1 - t0).as_secs_f64(),
            backward: (t2 - t1).as_secs_f64(),
            opt: (t3 - t2).as_secs_f64(),
            cpu: cpu_seconds() - c0,
            cpu_loss: c1 - c0,
            cpu_bwd: c2 - c1,
            rollout: 0.0,
        })
    }
}

/// A stage's step and its decoder-only step, alternating one by one after one warm-up each, so
/// both see the same machine (a shared VM's speed drifts by tens of percent within a minute):
/// the medians of each, and the medians of the per-pair ratios (wall, process CPU).
struct Paired {
    step: StepTimes,
    decoder: StepTimes,
    ratio: f64,
    ratio_cpu: f64,
}

fn timed_pair(
    reps: usize,
    mut f: impl FnMut() -> Result<StepTimes>,
    mut g: impl FnMut() -> Result<StepTimes>,
) -> Result<Paired> {
    f()?;
    g()?;
    let (mut fs, mut gs) = (Vec::with_capacity(reps), Vec::with_capacity(reps));
    for _ in 0..reps {
        fs.push(f()?);
        gs.push(g()?);
    }
    let ratio = |m: fn(&StepTimes) -> f64| median(fs.iter().zip(&gs).map(|(a, b)| m(a) / m(b)).collect());
    Ok(Paired {
        ratio: ratio(StepTimes::total),
        ratio_cpu: ratio(|t| t.cpu),
        step: median_times(&fs),
        decoder: median_times(&gs),
    })
}

/// Median process CPU seconds of `reps` runs of `f` after one warm-up (CPU time, not wall: on a
/// shared machine the wall clock also counts waiting for a core).
fn secs(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut ts = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = cpu_seconds();
        f()?;
        ts.push(cpu_seconds() - t);
    }
    Ok(median(ts))
}

/// Everything a stage needs, built once.
struct Bench {
    cfg: Config,
    clips: Vec<Clip>,
    cb: Codebook,
    model: Model,
    bank: Vec<Vec<Vec<u32>>>,
    dev: Device,
}

impl Bench {
    fn new() -> Result<Self> {
        let cfg = Config::load(Some(std::path::Path::new("configs/demo.toml")), &[])?;
        let dev = Device::Cpu;
        let t = Instant::now();
        let clips: Vec<Clip> = (0..CLIPS)
            .map(|i| {
                lcdrive::world::synth::synth_clip(
                    &cfg,
                    Scenario::ALL[i % Scenario::ALL.len()],
                    i as u64,
                    format!("bench-{i}"),
                )
            })
            .collect();
        let cb = Codebook::fit(&training_deltas(&clips), &cfg.codebook, cfg.seed)?;
        let (images, hw) = lcdrive::run::image_geometry(&clips, "bench clips")?;
        let mut model = build(&cfg, &spec(&cfg, cb.k(), images, hw), &dev)?;
        if !cfg.vit.trainable {
            // As the job trains with a frozen ViT: its features computed once per clip.
            let refs: Vec<&Clip> = clips.iter().collect();
            let cache = lcdrive::model::vla::FeatureCache::build(&model.vla.vit, &refs, images, 64, &dev)?;
            model.vla.set_feature_cache(cache);
        }
        let (k, b) = (cfg.vla.k, cfg.vla.b);
        let codes = gt_codes(&cb, &clips);
        let bank = codes
            .iter()
            .map(|c| {
                (0..b)
                    .map(|br| c[..k * BLOCK].iter().map(|&x| (x + 7 * br as u32) % cb.k() as u32).collect())
                    .collect()
            })
            .collect();
        eprintln!(
            "setup: {CLIPS} clips, codebook k = {}, model built in {:.1} s",
            cb.k(),
            t.elapsed().as_secs_f64()
        );
        Ok(Self { cfg, clips, cb, model, bank, dev })
    }

    fn layout(&self, v: Variant) -> Layout {
        let s = &self.model.vla.spec;
        s.layout_spec(v, 0).build(&s.vocab())
    }

    fn sft(&self, variant: Variant) -> Sft<'_> {
        let codes = gt_codes(&self.cb, &self.clips);
        Sft {
            vla: &self.model.vla,
            lwm: variant.uses_lwm().then_some(&self.model.lwm),
            codebook: &self.cb,
            layout: self.layout(variant),
            train: &self.clips,
            val: &self.clips[..0],
            train_codes: codes,
            val_codes: Vec::new(),
            bank: (variant == Variant::Latent).then(|| self.bank.clone()),
            stage1: Stage1Opts {
                lambda: self.cfg.train.lambda_lwm,
                lwm_loss: self.cfg.train.lwm_loss,
                proposal_ce: self.cfg.train.proposal_ce_weight,
                stop_grad_targets: self.cfg.train.stop_grad_targets,
            },
            val_batch: 16,
            val_ade_clips: 0,
            token_noise: self.cfg.train.token_noise,
        }
    }

    /// Stage 0/1 parameters (as `train::stages::run_sft`: the LWM trains when `train.train_lwm`).
    fn sft_params(&self) -> Params {
        let lwm = format!("{}.", lcdrive::lwm::PREFIX);
        sorted_params(&self.model.varmap)
            .into_iter()
            .filter(|(n, _)| self.cfg.train.train_lwm || !n.starts_with(&lwm))
            .filter(|(n, _)| self.cfg.vit.trainable || !n.starts_with("vit."))
            .collect()
    }

    /// Stage 2 parameters (as `run_grpo`: no LWM, no f_phi).
    fn grpo_params(&self) -> Params {
        let lwm = format!("{}.", lcdrive::lwm::PREFIX);
        sorted_params(&self.model.varmap)
            .into_iter()
            .filter(|(n, _)| !n.starts_with(&lwm) && !n.starts_with("vla.lwm_head"))
            .filter(|(n, _)| self.cfg.vit.trainable || !n.starts_with("vit."))
            .collect()
    }

    fn grpo(&self) -> Result<Grpo<'_, LatentPolicy<'_>>> {
        let policy = LatentPolicy::new(
            &self.model.vla,
            Variant::Latent,
            Some(&self.model.lwm),
            None,
            &self.cb.deltas,
            &self.cfg.grpo,
        )?;
        let val = ValSampling { temperature: 0.6, top_p: 0.98, samples: 6, seed: 0, chunk: 4 };
        Ok(Grpo::new(policy, &self.cb.deltas, &self.clips, &self.clips[..0], self.cfg.grpo.clone(), val))
    }

    /// A stage's step closure state: objective, optimiser, batches, rng.
    fn sft_stepper(&self, variant: Variant) -> (Sft<'_>, AdamW, BatchSampler, Rng) {
        let b = self.cfg.train.stage0.batch;
        (
            self.sft(variant),
            AdamW::new(self.sft_params(), AdamWConfig::default()).unwrap(),
            BatchSampler::new(CLIPS, b, 0),
            lcdrive::rng::rng_for(0, "bench", 0),
        )
    }
}

fn line(name: &str, rows: usize, tokens: usize, t: &StepTimes) {
    let roll = if t.rollout > 0.0 {
        format!(" (rollout {:.3} s, learner {:.3} s)", t.rollout, t.loss - t.rollout)
    } else {
        String::new()
    };
    println!(
        "{name:<26} {rows:>3} × {tokens:>3} tok: step {:.3} s = loss fwd {:.3}{roll} + bwd {:.3} + clip/AdamW {:.4} s  [CPU {:.3} s: fwd {:.3} + bwd {:.3}]",
        t.total(),
        t.loss,
        t.backward,
        t.opt,
        t.cpu,
        t.cpu_loss,
        t.cpu_bwd
    );
}

fn main() -> Result<()> {
    lcdrive::nn::keep_freed_memory();
    lcdrive::nn::on_pool(None, bench_main)
}

/// A second process looping Stage-0 steps (this bench's `--only stage0`), killed when dropped.
struct BusyCore(std::process::Child);

impl BusyCore {
    /// Start it and wait until its loop runs (its setup line is printed just before).
    fn start() -> Result<Self> {
        use std::io::BufRead;
        let mut child = std::process::Command::new(std::env::current_exe()?)
            .args(["--bench", "--only", "stage0", "--steps", "1000000000"])
            .env("RAYON_NUM_THREADS", "1")
            .stdout(std::process::Stdio::piped())
            .spawn()?;
        let out = child.stdout.take().expect("piped stdout");
        let mut lines = std::io::BufReader::new(out).lines();
        loop {
            match lines.next() {
                Some(l) => {
                    if l?.starts_with("layouts:") {
                        break;
                    }
                }
                None => anyhow::bail!("--busy: the Stage-0 loop exited before it started"),
            }
        }
        // Keep draining its stdout on a thread so the child never blocks on a full pipe.
        std::thread::spawn(move || lines.for_each(drop));
        Ok(Self(child))
    }
}

impl BusyCore {
    /// Fails if the loop ended before the measurements did: they were then not taken busy.
    fn ensure_running(&mut self) -> Result<()> {
        match self.0.try_wait()? {
            None => Ok(()),
            Some(st) => anyhow::bail!(
                "--busy: the Stage-0 loop beside this one exited ({st}) during the measurements"
            ),
        }
    }
}

impl Drop for BusyCore {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn bench_main() -> Result<()> {
    let reps: usize = arg("--reps").unwrap_or(9);
    let mut busy = if std::env::args().any(|a| a == "--busy") {
        let b = BusyCore::start()?;
        println!("--busy: a Stage-0 training loop runs in process {} beside this one", b.0.id());
        Some(b)
    } else {
        None
    };
    let bench = Bench::new()?;
    let cfg = &bench.cfg;
    let b01 = cfg.train.stage0.batch;
    assert_eq!(b01, cfg.train.stage1.batch, "the demo's Stage 0 and 1 share a batch size");
    let b2 = cfg.train.stage2.batch;
    let g = cfg.grpo.group;
    let (l0, l1) = (bench.layout(Variant::Lwm0), bench.layout(Variant::Latent));
    println!(
        "demo shapes: decoder {} × {} layers, ViT {} × {} at {}×{}, {} images/clip; K {} B {} M {}; LWM d {} × {} agents; {} codes; rayon threads {}",
        cfg.model.decoder.hidden_size,
        cfg.model.decoder.num_hidden_layers,
        cfg.model.vit.hidden_size,
        cfg.model.vit.num_hidden_layers,
        cfg.camera.width,
        cfg.camera.height,
        bench.model.vla.spec.images_per_clip,
        cfg.vla.k,
        cfg.vla.b,
        cfg.lwm.queries,
        cfg.lwm.d_lwm,
        cfg.lwm.agents,
        bench.cb.k(),
        rayon::current_num_threads()
    );
    println!(
        "layouts: lwm0 {} tokens ({} predicted), latent {} tokens ({} predicted, {} LWM states); median of {reps} steps after 1 warm-up",
        l0.len(),
        l0.predictions.len(),
        l1.len(),
        l1.predictions.len(),
        l1.lwm_heads.len()
    );

    if let Some(only) = arg::<String>("--only") {
        let steps: usize = arg("--steps").unwrap_or(20);
        let t = Instant::now();
        match only.as_str() {
            "stage0" | "stage1" => {
                let v = if only == "stage0" { Variant::Lwm0 } else { Variant::Latent };
                let (mut obj, mut opt, mut bs, mut rng) = bench.sft_stepper(v);
                for _ in 0..steps {
                    runner_step(&mut obj, &mut opt, &mut bs, &mut rng)?;
                }
            }
            "stage2" => {
                let mut obj = bench.grpo()?;
                let mut opt = AdamW::new(bench.grpo_params(), AdamWConfig::default())?;
                let mut bs = BatchSampler::new(CLIPS, b2, 0);
                let mut rng = lcdrive::rng::rng_for(0, "bench", 2);
                for _ in 0..steps {
                    runner_step(&mut obj, &mut opt, &mut bs, &mut rng)?;
                }
            }
            "decoder" => {
                let mut d = DecoderOnly::new(&bench.model, b01, &l1, &bench.dev)?;
                for _ in 0..steps {
                    d.step()?;
                }
            }
            "vit" | "targets" => {
                let clips: Vec<&Clip> = bench.clips[..b01].iter().collect();
                let images = image_batch(&clips, &bench.dev)?;
                let treqs = TargetRequests::new(&bench, b01)?;
                let ws = block_windows(&treqs.requests(&clips), bench.model.lwm.cfg.agents)?;
                let refs: Vec<&Window> = ws.iter().collect();
                let twb = WindowBatch::new(&refs, &bench.dev)?;
                for _ in 0..steps {
                    if only == "vit" {
                        component_step(&|| Ok(bench.model.vla.embed_images(&images)?))?;
                    } else {
                        component_step(&|| Ok(bench.model.lwm.encode(&twb)?))?;
                    }
                }
            }
            o => anyhow::bail!("--only {o}: stage0 | stage1 | stage2 | decoder | vit | targets"),
        }
        println!("--only {only}: {steps} steps in {:.2} s", t.elapsed().as_secs_f64());
        return busy.as_mut().map_or(Ok(()), BusyCore::ensure_running);
    }

    let breakdown_too = std::env::args().any(|a| a == "--breakdown");
    let (p0, vit0) = {
        let (mut obj, mut opt, mut bs, mut rng) = bench.sft_stepper(Variant::Lwm0);
        let mut d = DecoderOnly::new(&bench.model, b01, &l0, &bench.dev)?;
        let p0 = timed_pair(reps, || runner_step(&mut obj, &mut opt, &mut bs, &mut rng), || d.step())?;
        // The ViT's forward + backward against the same decoder-only step, paired as well, so
        // that what a frozen ViT run once per clip would leave of Stage 0 is measured at one
        // moment (the shared VM drifts; a difference of medians from two minutes apart does not).
        let vit0 = if breakdown_too {
            let clips: Vec<&Clip> = bench.clips[..b01].iter().collect();
            let images = image_batch(&clips, &bench.dev)?;
            let vit_step = || -> Result<StepTimes> {
                let (c0, t0) = (cpu_seconds(), Instant::now());
                component_step(&|| Ok(bench.model.vla.embed_images(&images)?))?;
                Ok(StepTimes {
                    loss: t0.elapsed().as_secs_f64(),
                    cpu: cpu_seconds() - c0,
                    ..Default::default()
                })
            };
            Some(timed_pair(reps, vit_step, || d.step())?)
        } else {
            None
        };
        (p0, vit0)
    };
    let p1 = {
        let (mut obj, mut opt, mut bs, mut rng) = bench.sft_stepper(Variant::Latent);
        let mut d = DecoderOnly::new(&bench.model, b01, &l1, &bench.dev)?;
        timed_pair(reps, || runner_step(&mut obj, &mut opt, &mut bs, &mut rng), || d.step())?
    };
    let p2 = {
        let mut obj = bench.grpo()?;
        let mut opt = AdamW::new(bench.grpo_params(), AdamWConfig::default())?;
        let mut bs = BatchSampler::new(CLIPS, b2, 0);
        let mut rng = lcdrive::rng::rng_for(0, "bench", 2);
        let mut d = DecoderOnly::new(&bench.model, b2 * g, &l1, &bench.dev)?;
        timed_pair(reps, || runner_step(&mut obj, &mut opt, &mut bs, &mut rng), || d.step())?
    };
    let (s0, s1, s2) = (p0.step, p1.step, p2.step);
    line("stage 0 lwm0", b01, l0.len(), &s0);
    line("decoder-only (stage 0)", b01, l0.len(), &p0.decoder);
    line("stage 1 latent", b01, l1.len(), &s1);
    line("decoder-only (stage 1)", b01, l1.len(), &p1.decoder);
    line("stage 2 latent (GRPO)", b2 * g, l1.len(), &s2);
    line("decoder-only (stage 2)", b2 * g, l1.len(), &p2.decoder);
    let learner = StepTimes { loss: s2.loss - s2.rollout, ..s2 };
    println!(
        "ratios, step / decoder-only step, median over {reps} alternating pairs (wall; issue 21 targets: stage 0 ≤ 1.3, stage 1 ≤ 1.5):"
    );
    println!(
        "  stage 0 lwm0 {:.2}×   stage 1 latent {:.2}×   stage 2 {:.2}× (learner only, without the rollout, of the medians: {:.2}×)",
        p0.ratio,
        p1.ratio,
        p2.ratio,
        learner.total() / p2.decoder.total()
    );
    println!(
        "  same on process CPU time: stage 0 {:.2}×   stage 1 {:.2}×   stage 2 {:.2}×",
        p0.ratio_cpu, p1.ratio_cpu, p2.ratio_cpu
    );
    println!(
        "  wall / CPU: stage 0 {:.2}, stage 1 {:.2}, stage 2 {:.2} (above 1 with one thread: the step waited for a core)",
        s0.total() / s0.cpu,
        s1.total() / s1.cpu,
        s2.total() / s2.cpu
    );

    if let Some(v) = vit0.as_ref().filter(|_| bench.cfg.vit.trainable) {
        // With a trainable ViT: what freezing it would leave (an upper bound on the saving, since
        // the adapter and the random-weighted loss are timed with the ViT here). With the frozen
        // ViT the step above already is that.
        println!(
            "  stage 0 less the ViT + adapter's fwd + bwd (paired: {:.2}× the decoder-only step), as if the ViT were frozen and run once per clip: {:.2}×",
            v.ratio,
            p0.ratio - v.ratio
        );
    }
    if breakdown_too {
        breakdown(&bench, reps, &s0, &s1)?;
    }
    busy.as_mut().map_or(Ok(()), BusyCore::ensure_running)
}

/// The Stage-1 action-conditioned target requests of the first `b` clips: one per (clip, branch
/// state) of the latent layout, the bank's codes as actions (as `Sft` builds them).
struct TargetRequests {
    states: Vec<(usize, usize)>,
    deltas: Vec<Vec<Vec<Pose2>>>,
}

impl TargetRequests {
    fn new(bench: &Bench, b: usize) -> Result<Self> {
        let states: Vec<(usize, usize)> = bench
            .layout(Variant::Latent)
            .lwm_heads
            .iter()
            .filter_map(|(_, r)| match r {
                LwmRef::Branch { b, t } => Some((*b, *t)),
                LwmRef::Zero => None,
            })
            .collect();
        let deltas = (0..b)
            .map(|ci| {
                states
                    .iter()
                    .map(|&(br, t)| {
                        bench.bank[ci][br][t * BLOCK..(t + 1) * BLOCK]
                            .iter()
                            .map(|&c| bench.cb.deltas[c as usize])
                            .collect()
                    })
                    .collect()
            })
            .collect();
        Ok(Self { states, deltas })
    }

    fn requests<'a>(&'a self, clips: &[&'a Clip]) -> Vec<BlockRequest<'a>> {
        let mut reqs = Vec::new();
        for (ci, d) in self.deltas.iter().enumerate() {
            for (si, &(_, t)) in self.states.iter().enumerate() {
                reqs.push(BlockRequest { clip: clips[ci], block: t, deltas: &d[si], earlier: None });
            }
        }
        reqs
    }
}

/// One forward + backward of a component with a random-weighted sum as the loss (`--only vit`,
/// `--only targets`: what `perf record` of a component loops over).
fn component_step(f: &dyn Fn() -> Result<Tensor>) -> Result<()> {
    let y = f()?;
    let r = Tensor::randn(0f32, 1.0, y.shape(), y.device())?;
    (y * r)?.sum_all()?.backward()?;
    Ok(())
}

/// Component costs in isolation at Stage 0/1's shapes: forward, and forward + backward (a
/// random-weighted sum as the loss, so every parameter of the component gets a gradient).
fn breakdown(bench: &Bench, reps: usize, s0: &StepTimes, s1: &StepTimes) -> Result<()> {
    let dev = &bench.dev;
    let vla = &bench.model.vla;
    let lwm = &bench.model.lwm;
    let b = bench.cfg.train.stage1.batch;
    let clips: Vec<&Clip> = bench.clips[..b].iter().collect();
    let l1 = bench.layout(Variant::Latent);
    let l0 = bench.layout(Variant::Lwm0);
    let mut rows: BTreeMap<&str, (f64, f64)> = BTreeMap::new();
    let fb = |f: &dyn Fn() -> Result<Tensor>| -> Result<(f64, f64)> {
        let fwd = secs(reps, || Ok(f().map(|_| ())?))?;
        let both = secs(reps, || {
            let y = f()?;
            let r = Tensor::randn(0f32, 1.0, y.shape(), y.device())?;
            (y * r)?.sum_all()?.backward()?;
            Ok(())
        })?;
        Ok((fwd, both))
    };

    // Input assembly: images, ego, LWM windows (inputs and targets).
    let images = image_batch(&clips, dev)?;
    let ego = ego_batch(&clips, &vla.spec.vla, dev)?;
    let t_img = secs(reps, || {
        image_batch(&clips, dev)?;
        ego_batch(&clips, &vla.spec.vla, dev)?;
        Ok(())
    })?;
    let n = lwm.cfg.agents;
    let t_win = secs(reps, || {
        let ws: Vec<Window> = clips.iter().map(|c| history_window(c, n)).collect();
        let refs: Vec<&Window> = ws.iter().collect();
        WindowBatch::new(&refs, dev)?;
        Ok(())
    })?;
    let reqs_owned = TargetRequests::new(bench, b)?;
    let reqs = reqs_owned.requests(&clips);
    let t_tw = secs(reps, || {
        let ws = block_windows(&reqs, n)?;
        let refs: Vec<&Window> = ws.iter().collect();
        WindowBatch::new(&refs, dev)?;
        Ok(())
    })?;
    rows.insert("a. input assembly: images + ego", (t_img, t_img));
    rows.insert("b. input assembly: LWM_0 windows", (t_win, t_win));
    rows.insert("c. input assembly: target windows", (t_tw, t_tw));

    rows.insert("d. ViT + adapter (embed_images)", fb(&|| Ok(vla.embed_images(&images)?))?);
    rows.insert("e. ego tokens (embed_ego)", fb(&|| Ok(vla.embed_ego(&ego)?))?);
    let ws: Vec<Window> = clips.iter().map(|c| history_window(c, n)).collect();
    let refs: Vec<&Window> = ws.iter().collect();
    let wb = WindowBatch::new(&refs, dev)?;
    rows.insert("f. LWM encoder, LWM_0 inputs", fb(&|| Ok(lwm.encode(&wb)?))?);
    let tws = block_windows(&reqs, n)?;
    let trefs: Vec<&Window> = tws.iter().collect();
    let twb = WindowBatch::new(&trefs, dev)?;
    // The encoder computes the present agents only: their share of the padded batch.
    for (name, w) in [("LWM_0", &wb), ("targets", &twb)] {
        println!(
            "{name} windows: {} × {} slots, {} agents computed ({:.0} %)",
            w.len(),
            w.slots(),
            w.present(),
            100.0 * w.present() as f64 / (w.len() * w.slots()) as f64
        );
    }
    rows.insert("g. LWM encoder, action-conditioned targets", fb(&|| Ok(lwm.encode(&twb)?))?);
    let d = vla.d_model();
    let s = l1.lwm_heads.len();
    let hs = Var::from_tensor(&Tensor::randn(0f32, 1.0, (b, s, d), dev)?)?;
    rows.insert("h. f_phi head", fb(&|| Ok(vla.lwm_head(hs.as_tensor())?))?);
    let lwm_vecs = Tensor::randn(0f32, 1.0, (b, s, lwm.cfg.queries, lwm.cfg.d_lwm), dev)?;
    rows.insert("i. LWM input projection (embed_lwm)", fb(&|| Ok(vla.embed_lwm(&lwm_vecs)?))?);
    // The decoder body alone at each layout's length.
    for (name, l) in [("j. decoder body, lwm0 length", &l0), ("k. decoder body, latent length", &l1)] {
        let emb = Tensor::randn(0f32, 0.02, (b, l.len(), d), dev)?;
        rows.insert(name, fb(&|| Ok(vla.decoder.forward_embeds(&emb, 0, None)?))?);
    }
    // Head + CE through log_softmax + gather + per-kind means (how Sft computed it before it used
    // two fused CE nodes) vs one fused CE.
    let p = l1.predictions.len();
    let hp = Var::from_tensor(&Tensor::randn(0f32, 1.0, (b, p, d), dev)?)?;
    let codes = vla.spec.codes;
    let tgt = Tensor::new((0..b * p).map(|i| ((i * 7919) % codes) as u32).collect::<Vec<_>>(), dev)?;
    let sft_ce = || -> Result<Tensor> {
        let logits = vla.action_logits(hp.as_tensor())?;
        let lsm = candle_nn::ops::log_softmax(&logits.reshape((b * p, codes))?, D::Minus1)?;
        let nll = lsm.gather(&tgt.unsqueeze(1)?, 1)?.squeeze(1)?.neg()?.reshape((b, p))?;
        let fin = Tensor::new((p - 64..p).map(|i| i as u32).collect::<Vec<_>>(), dev)?;
        let prop = Tensor::new((0..p - 64).map(|i| i as u32).collect::<Vec<_>>(), dev)?;
        let l = (nll.index_select(&fin, 1)?.mean_all()? + nll.index_select(&prop, 1)?.mean_all()?)?;
        let _: Vec<u32> = lsm.argmax(D::Minus1)?.to_vec1()?;
        Ok(l)
    };
    let fused_ce = || -> Result<Tensor> {
        let logits = vla.action_logits(hp.as_tensor())?;
        Ok(lcdrive::nn::cross_entropy(&logits.reshape((b * p, codes))?, &tgt)?)
    };
    let ce = |f: &dyn Fn() -> Result<Tensor>| -> Result<(f64, f64)> {
        Ok((secs(reps, || Ok(f().map(|_| ())?))?, secs(reps, || Ok(f()?.backward().map(|_| ())?))?))
    };
    rows.insert("l. lm head + log_softmax + gather + per-kind means", ce(&sft_ce)?);
    rows.insert("m. lm head + one fused CE over all positions (latent)", ce(&fused_ce)?);

    println!(
        "\ncomponents in isolation, Stage 0/1 shapes (batch {b}; {} target windows), median of {reps}:",
        reqs.len()
    );
    println!("{:<52} {:>13} {:>13}", "component", "forward CPU", "fwd + bwd CPU");
    for (k, (f, fb)) in &rows {
        println!("{k:<52} {:>10.1} ms {:>10.1} ms", f * 1e3, fb * 1e3);
    }
    println!(
        "full steps for reference (CPU): stage 0 {:.1} ms, stage 1 {:.1} ms",
        s0.cpu * 1e3,
        s1.cpu * 1e3
    );
    Ok(())
}
