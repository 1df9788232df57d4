//! Model planners: `lcdrive eval --planner model --run RUN_DIR [--lwm pred|gt]` samples a trained
//! VLA (any stage: `none`, `lwm0`, `latent`) the way the paper evaluates it (§4.1): 6 completions
//! per clip at temperature 0.6 / top-p 0.98, generated with the KV cache (the samples of a clip
//! share its prefix), the 64 final codes decoded with the run's codebook. `--lwm gt` gives the
//! oracle rows (*): LWM_0 and every LWM_{t+1} encoded from GT boxes re-centred along the model's
//! own proposals.
//!
//! Every completion samples from its own RNG stream, drawn from the clip's evaluation RNG, so the
//! result depends only on the seed and the clip's index, never on batching or sharding.
//!
//! Inference cost (App. C) is counted from the rollouts: reasoning tokens per completion
//! ((10 + M)·K·B + 1 + M + B for latent CoT — checked against [`LayoutSpec::reasoning_tokens`])
//! and sequential decoder forward calls per clip; wall-clock latency is measured separately at
//! batch 1 ([`measure_latency`]).
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use rand::{Rng as _, SeedableRng};
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::planner::{Plan, Planner};
use crate::codebook::Codebook;
use crate::config::LwmSource;
use crate::config::SamplingConfig;
use crate::data::Clip;
use crate::geometry::Pose2;
use crate::model::generate::{generate, GenInputs, Rewrite, Rollout};
use crate::model::inputs::ego_batch;
use crate::model::sampling::Sampler;
use crate::model::sequence::{reasoning_tokens, Layout, LayoutSpec, Variant, BLOCK, TRAJ_LEN};
use crate::rng::Rng;
use crate::run::{load_run, Model, RunInfo};

/// An evaluation-time usage ablation of a latent row (`eval --ablate`): the reasoning is sampled
/// as usual, then the final action reads it rewritten ([`Rewrite`]). Each asks whether the
/// action reads a part of its reasoning; a row that uses it loses ADE under each.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Ablation {
    /// Every LWM_{t+1} encoded from another clip's GT boxes (clip i of the split reads clip
    /// i + n/2's) along the row's own proposals: a scene that is not this one (`--lwm gt`).
    OtherClipLwm,
    /// Every LWM_{t+1} replaced by the clip's LWM_0: the proposals' consequences removed, the
    /// scene kept.
    Lwm0,
    /// The branches' proposal blocks swapped (rotated for B > 2), each LWM state left in place:
    /// every proposal is followed by another proposal's consequences.
    SwapProposals,
    /// The proposal blocks replaced by the frozen teacher's samples (the first non-reasoning run
    /// in the row's `init` chain, sampled as the proposal bank is: GT LWM_0, the row's
    /// temperature and top-p), the LWM states computed along them.
    TeacherProposals,
}

impl Ablation {
    pub const ALL: [Ablation; 4] =
        [Ablation::OtherClipLwm, Ablation::Lwm0, Ablation::SwapProposals, Ablation::TeacherProposals];

    /// The name on the command line and in eval.json.
    pub fn name(self) -> String {
        clap::ValueEnum::to_possible_value(&self).expect("every ablation has a name").get_name().to_string()
    }

    /// What the final action reads instead, for tables.
    pub fn describe(self) -> &'static str {
        match self {
            Ablation::OtherClipLwm => "every LWM_{t+1} from another clip's boxes",
            Ablation::Lwm0 => "every LWM_{t+1} replaced by LWM₀",
            Ablation::SwapProposals => "the two branches' proposals swapped, LWM states in place",
            Ablation::TeacherProposals => "proposals replaced by the frozen teacher's samples",
        }
    }
}

/// The frozen teacher of [`Ablation::TeacherProposals`].
pub struct TeacherPlanner {
    pub run: PathBuf,
    pub model: Model,
    pub layout: Layout,
}

/// What a model row is, as written to eval.json (`model`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelRow {
    /// The run directory and the checkpoint step evaluated.
    pub run: PathBuf,
    pub step: u64,
    /// Training stage of the run (`0`, `1`, `2`); stage 2 is the RL row.
    pub stage: String,
    pub variant: Variant,
    pub rl: bool,
    /// Where LWM tokens come from; `null` for the `none` variant (it has none).
    pub lwm: Option<LwmSource>,
    /// Reasoning depth, branches and LWM tokens per state of the layout.
    pub k: usize,
    pub b: usize,
    pub m: usize,
    /// The run's own (training) seed; the evaluation seed is the file's `seed`.
    pub run_seed: u64,
    pub temperature: f64,
    pub top_p: f64,
    /// Optimiser steps of the run and the runs it was initialised from (its training budget).
    #[serde(default)]
    pub train_steps: Option<u64>,
    /// Text rows: what the run was taught to write (`text.rationale`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rationale: Option<crate::config::RationaleSource>,
    /// A usage ablation (`--ablate`), and the teacher run of `teacher-proposals`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ablation: Option<Ablation>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher: Option<PathBuf>,
}

impl ModelRow {
    /// The table label: variant, `*` for GT LWM, `+ RL` for stage 2, and the LWM source, e.g.
    /// `latent (pred LWM)`, `latent* + RL (GT LWM)`, `none`.
    pub fn label(&self) -> String {
        let star = if self.lwm == Some(LwmSource::Gt) { "*" } else { "" };
        let rl = if self.rl { " + RL" } else { "" };
        let src = match self.lwm {
            Some(LwmSource::Gt) => " (GT LWM)",
            Some(LwmSource::Pred) => " (pred LWM)",
            None => "",
        };
        let ablated = self.ablation.map(|a| format!(", ablated: {}", a.name())).unwrap_or_default();
        format!("{}{star}{rl}{src}{ablated}", self.variant.name())
    }
}

/// A trained VLA as a [`Planner`].
pub struct ModelPlanner {
    pub model: Model,
    pub info: RunInfo,
    pub codebook: Codebook,
    pub layout: Layout,
    pub source: LwmSource,
    pub sampling: SamplingConfig,
    pub row: ModelRow,
    /// Text-CoT runs: the run's tokenizer and text length limit.
    pub text: Option<crate::eval::text::TextPlanning>,
    /// `--ablate`: the teacher (`teacher-proposals`) and each clip's donor (`other-clip-lwm`,
    /// by clip id; [`ModelPlanner::set_donors`]).
    pub teacher: Option<TeacherPlanner>,
    pub donors: std::collections::HashMap<String, Clip>,
}

impl ModelPlanner {
    /// Load the newest checkpoint of `run` on `dev`. `--lwm gt` on a model without LWM tokens and
    /// text-CoT runs are errors.
    pub fn load(
        run: &Path,
        source: LwmSource,
        sampling: &SamplingConfig,
        dev: &candle_core::Device,
    ) -> Result<Self> {
        let info = RunInfo::read(run)?;
        if !info.variant.uses_lwm() && source == LwmSource::Gt {
            bail!(
                "{}: --lwm gt: variant `{}` has no LWM tokens (use --lwm pred)",
                run.display(),
                info.variant.name()
            );
        }
        let (model, info, codebook) = load_run(run, dev)?;
        let run_cfg = info.config()?;
        let step = crate::run::checkpoint::list(run)?.last().copied().unwrap_or(0);
        let spec = model.vla.spec.clone();
        let layout = spec.layout_spec(info.variant, 0).build(&spec.vocab());
        let text = match info.variant {
            Variant::Text => Some(crate::eval::text::TextPlanning {
                tok: crate::text::tokenizer::load_run_tokenizer(run)?,
                max_len: run_cfg.text.max_len,
                rationale: run_cfg.text.rationale,
            }),
            _ => None,
        };
        let row = ModelRow {
            run: std::fs::canonicalize(run).unwrap_or_else(|_| run.to_path_buf()),
            step,
            stage: info.stage.clone(),
            variant: info.variant,
            rl: info.stage == "2",
            lwm: info.variant.uses_lwm().then_some(source),
            k: if info.variant == Variant::Latent { layout.spec.k } else { 0 },
            b: if info.variant == Variant::Latent { layout.spec.b } else { 0 },
            m: if info.variant.uses_lwm() { layout.spec.m } else { 0 },
            run_seed: run_cfg.seed,
            temperature: sampling.temperature,
            top_p: sampling.top_p,
            train_steps: crate::run::training_steps(run),
            rationale: (info.variant == Variant::Text).then_some(run_cfg.text.rationale),
            ablation: None,
            teacher: None,
        };
        Ok(ModelPlanner {
            model,
            info,
            codebook,
            layout,
            source,
            sampling: sampling.clone(),
            row,
            text,
            teacher: None,
            donors: Default::default(),
        })
    }

    /// Evaluate under `ablation`: a latent row only; `other-clip-lwm` needs `--lwm gt`;
    /// `teacher-proposals` loads the teacher from the row's `init` chain onto `dev`.
    pub fn with_ablation(mut self, ablation: Ablation, dev: &candle_core::Device) -> Result<Self> {
        let run = self.row.run.display().to_string();
        if self.info.variant != Variant::Latent {
            bail!(
                "{run}: --ablate {}: variant `{}` has no latent reasoning",
                ablation.name(),
                self.info.variant.name()
            );
        }
        if ablation == Ablation::OtherClipLwm && self.source != LwmSource::Gt {
            bail!("{run}: --ablate other-clip-lwm encodes another clip's GT boxes: it needs --lwm gt");
        }
        if ablation == Ablation::SwapProposals && self.layout.spec.b < 2 {
            bail!("{run}: --ablate swap-proposals needs two branches (vla.b = {})", self.layout.spec.b);
        }
        if ablation == Ablation::TeacherProposals {
            let dir = teacher_of(&self.row.run)?;
            let (model, tinfo, _) = load_run(&dir, dev)?;
            if tinfo.codebook_hash != self.info.codebook_hash {
                bail!("{run}: its teacher {} speaks another codebook", dir.display());
            }
            let spec = model.vla.spec.clone();
            let layout = spec.layout_spec(tinfo.variant, 0).build(&spec.vocab());
            self.row.teacher = Some(std::fs::canonicalize(&dir).unwrap_or(dir.clone()));
            self.teacher = Some(TeacherPlanner { run: dir, model, layout });
        }
        self.row.ablation = Some(ablation);
        Ok(self)
    }

    /// `other-clip-lwm`: clip i of `split` reads the LWM states of clip (i + n/2) mod n (another
    /// clip for n ≥ 2, the same whatever the batching or sharding).
    pub fn set_donors(&mut self, split: &[Clip]) -> Result<()> {
        let n = split.len();
        if n < 2 {
            bail!("--ablate other-clip-lwm needs at least two clips (the split has {n})");
        }
        self.donors = (0..n).map(|i| (split[i].id.clone(), split[(i + n / 2) % n].clone())).collect();
        Ok(())
    }

    /// The clips must have the camera geometry the model was built for.
    pub fn check_clips(&self, clips: &[Clip], what: &str) -> Result<()> {
        for c in clips {
            let cam = c.cameras.as_ref().with_context(|| {
                format!("{what}: clip {}: field camera: missing (the model needs camera frames)", c.id)
            })?;
            let got = (cam.cameras * cam.frames, (cam.height, cam.width));
            if got != (self.info.images_per_clip, self.info.image_hw) {
                bail!(
                    "{what}: clip {}: field camera: {} images of {:?}, but the model was trained on {} of {:?}",
                    c.id,
                    got.0,
                    got.1,
                    self.info.images_per_clip,
                    self.info.image_hw
                );
            }
        }
        Ok(())
    }

    /// One stream per completion, drawn from its clip's RNG (rows are clip-major).
    fn streams(rngs: &mut [Rng], samples: usize) -> Vec<Rng> {
        let mut streams = Vec::with_capacity(rngs.len() * samples);
        for r in rngs.iter_mut() {
            for _ in 0..samples {
                streams.push(Rng::seed_from_u64(r.random::<u64>()));
            }
        }
        streams
    }

    /// `[completion][branch][block]`: the teacher's samples, B per completion, their first K·10
    /// codes. Their streams are drawn from the clips' RNGs after the completions' own.
    fn teacher_blocks(
        &self,
        t: &TeacherPlanner,
        clips: &[&Clip],
        samples: usize,
        rngs: &mut [Rng],
    ) -> Result<Vec<Vec<Vec<[u32; BLOCK]>>>> {
        let (k, b) = (self.layout.spec.k, self.layout.spec.b);
        let vla = &t.model.vla;
        let streams = Self::streams(rngs, samples * b);
        let mut sampler = Sampler::per_row(self.sampling.temperature, self.sampling.top_p, streams);
        let rolls = generate(
            vla,
            &GenInputs {
                layout: &t.layout,
                clips,
                images: &vla.vision_batch(clips)?,
                ego: &ego_batch(clips, &vla.spec.vla, vla.device())?,
                samples: samples * b,
                source: LwmSource::Gt,
                lwm: Some(&t.model.lwm),
                code_deltas: &self.codebook.deltas,
                rewrite: None,
            },
            &mut sampler,
        )
        .with_context(|| format!("teacher {}", t.run.display()))?;
        Ok(rolls
            .chunks(b)
            .map(|branches| {
                branches
                    .iter()
                    .map(|r| {
                        (0..k)
                            .map(|i| r.codes[i * BLOCK..(i + 1) * BLOCK].try_into().expect("a block"))
                            .collect()
                    })
                    .collect()
            })
            .collect())
    }

    fn rollouts(&self, clips: &[&Clip], samples: usize, rngs: &mut [Rng]) -> Result<Vec<Rollout>> {
        let vla = &self.model.vla;
        let dev = vla.device();
        let images = vla.vision_batch(clips)?;
        let ego = ego_batch(clips, &vla.spec.vla, dev)?;
        let streams = Self::streams(rngs, samples);
        let mut sampler = Sampler::per_row(self.sampling.temperature, self.sampling.top_p, streams);
        let (donors, blocks) = match (self.row.ablation, &self.teacher) {
            (Some(Ablation::OtherClipLwm), _) => {
                let d = clips
                    .iter()
                    .map(|c| self.donors.get(&c.id).with_context(|| format!("clip {}: no donor clip", c.id)))
                    .collect::<Result<Vec<&Clip>>>()?;
                (d, Vec::new())
            }
            (Some(Ablation::TeacherProposals), Some(t)) => {
                (Vec::new(), self.teacher_blocks(t, clips, samples, rngs)?)
            }
            _ => (Vec::new(), Vec::new()),
        };
        let rewrite = match self.row.ablation {
            None => None,
            Some(Ablation::OtherClipLwm) => Some(Rewrite::OtherClip(&donors)),
            Some(Ablation::Lwm0) => Some(Rewrite::Lwm0),
            Some(Ablation::SwapProposals) => Some(Rewrite::RotateProposals),
            Some(Ablation::TeacherProposals) => {
                ensure!(self.teacher.is_some(), "--ablate teacher-proposals: no teacher loaded");
                Some(Rewrite::Proposals(&blocks))
            }
        };
        generate(
            vla,
            &GenInputs {
                layout: &self.layout,
                clips,
                images: &images,
                ego: &ego,
                samples,
                source: self.source,
                lwm: Some(&self.model.lwm),
                code_deltas: &self.codebook.deltas,
                rewrite,
            },
            &mut sampler,
        )
    }
}

/// The frozen teacher of a reasoning run: the first run along its `init` chain (Stage 2 → its
/// Stage 1 → its Stage 0) that does not reason (`none` or `lwm0`), the run Stage 1 sampled its
/// proposal bank from unless `train --teacher` named another.
pub fn teacher_of(run: &Path) -> Result<PathBuf> {
    let mut dir = run.to_path_buf();
    for _ in 0..8 {
        let info = RunInfo::read(&dir)?;
        if matches!(info.variant, Variant::None | Variant::Lwm0) {
            return Ok(dir);
        }
        dir = info.init.with_context(|| {
            format!("{}: no --init recorded, so no frozen teacher to sample proposals from", dir.display())
        })?;
    }
    bail!("{}: no non-reasoning run within 8 steps of its init chain", run.display())
}

/// Reasoning positions a rollout actually fed (markers, LWM vectors, proposal codes), counted
/// from what was generated rather than from the layout.
fn counted_reasoning_tokens(r: &Rollout, spec: &LayoutSpec, d_lwm: usize) -> usize {
    if !spec.variant.uses_lwm() {
        return 0;
    }
    let vectors = |v: &Vec<f32>| v.len() / d_lwm;
    let branches: usize = r
        .proposals
        .iter()
        .zip(&r.lwm)
        .map(|(ps, ls)| 1 + ps.iter().map(|p| p.len()).sum::<usize>() + ls.iter().map(vectors).sum::<usize>())
        .sum();
    1 + vectors(&r.lwm0) + branches
}

/// Poses as `[x, y, yaw]` rounded to 1 mm / 1 mrad (the viz needs no more, and it keeps
/// eval.json small).
pub(super) fn poses_json(t: &[Pose2]) -> serde_json::Value {
    let r = |v: f64| (v * 1000.0).round() / 1000.0;
    json!(t.iter().map(|p| [r(p.x), r(p.y), r(p.yaw)]).collect::<Vec<_>>())
}

impl Planner for ModelPlanner {
    fn name(&self) -> String {
        self.row.label()
    }

    fn plan(&self, clip: &Clip, samples: usize, rng: &mut Rng) -> Result<Plan> {
        Ok(self.plan_batch(&[clip], samples, std::slice::from_mut(rng))?.remove(0))
    }

    fn plan_batch(&self, clips: &[&Clip], samples: usize, rngs: &mut [Rng]) -> Result<Vec<Plan>> {
        if let Some(t) = &self.text {
            let streams = Self::streams(rngs, samples);
            let (vla, cb) = (&self.model.vla, &self.codebook);
            return crate::eval::text::plan_batch(vla, cb, t, &self.sampling, clips, samples, streams);
        }
        let rolls = self.rollouts(clips, samples, rngs)?;
        ensure!(rolls.len() == clips.len() * samples, "generate returned {} rollouts", rolls.len());
        let expected = self.layout.spec.reasoning_tokens();
        let d_lwm = self.model.vla.spec.d_lwm;
        let mut plans = Vec::with_capacity(clips.len());
        for (c, clip) in clips.iter().enumerate() {
            let rs = &rolls[c * samples..(c + 1) * samples];
            let mut plan = Plan::default();
            let mut prop_poses = Vec::new();
            for r in rs {
                ensure!(r.clip == c && r.codes.len() == TRAJ_LEN, "clip {}: malformed rollout", clip.id);
                let n = counted_reasoning_tokens(r, &self.layout.spec, d_lwm);
                ensure!(
                    n == expected,
                    "clip {}: the completion fed {n} reasoning tokens, the layout has {expected}",
                    clip.id
                );
                plan.trajectories.push(self.codebook.decode(&Pose2::IDENTITY, &r.codes)?);
                if self.layout.spec.variant == Variant::Latent {
                    let branches: Vec<Vec<Pose2>> = r
                        .proposals
                        .iter()
                        .map(|blocks| {
                            let codes: Vec<u32> = blocks.iter().flatten().copied().collect();
                            self.codebook.decode(&Pose2::IDENTITY, &codes)
                        })
                        .collect::<Result<_>>()?;
                    prop_poses.push(branches);
                }
            }
            let e = &mut plan.extras;
            e.insert("reasoning_tokens".into(), json!(expected));
            e.insert("decoder_calls".into(), json!(rs[0].decoder_calls));
            e.insert("codes".into(), json!(rs.iter().map(|r| &r.codes).collect::<Vec<_>>()));
            e.insert(
                "trajectories".into(),
                json!(plan.trajectories.iter().map(|t| poses_json(t)).collect::<Vec<_>>()),
            );
            if !prop_poses.is_empty() {
                let codes: Vec<Vec<Vec<u32>>> = rs
                    .iter()
                    .map(|r| r.proposals.iter().map(|bl| bl.iter().flatten().copied().collect()).collect())
                    .collect();
                e.insert("proposal_codes".into(), json!(codes));
                e.insert(
                    "proposals".into(),
                    json!(prop_poses
                        .iter()
                        .map(|s| s.iter().map(|b| poses_json(b)).collect::<Vec<_>>())
                        .collect::<Vec<_>>()),
                );
                plan.proposals = prop_poses;
            }
            plans.push(plan);
        }
        Ok(plans)
    }
}

/// Wall-clock latency per clip at batch 1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Latency {
    /// Clips timed (the first N evaluated), completions per clip (1: one trajectory, what a
    /// deployed planner emits) and batch size (1).
    pub clips: usize,
    pub samples: usize,
    pub batch: usize,
    pub median_s: f64,
    pub p90_s: f64,
    pub mean_s: f64,
}

/// A model row's inference cost (App. C) and evaluation throughput, written to eval.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cost {
    /// Reasoning positions per completion, between the prefix and [TRAJ]: (10 + M)·K·B + specials
    /// ([LWM0], the M vectors of LWM_0, B branch markers); 0 for `none`, 1 + M for `lwm0`.
    pub reasoning_tokens: usize,
    /// The same as a formula with this row's numbers.
    pub reasoning_formula: String,
    /// Tokens sampled per completion: B·K·10 proposal codes + 64 final codes.
    pub sampled_tokens: usize,
    /// Sequential decoder forward calls per clip: one generate call, whose samples all advance
    /// together (prefix, LWM_0, one call per sampled token and per LWM state, markers).
    pub decoder_calls: usize,
    /// The main evaluation: wall seconds, clips/s at `batch_size` clips × `samples` completions,
    /// on `threads` rayon threads.
    pub eval_seconds: f64,
    pub clips_per_s: f64,
    pub batch_size: usize,
    pub samples: usize,
    pub threads: usize,
    /// `null` with `--latency 0`.
    pub latency: Option<Latency>,
}

impl Cost {
    /// From the evaluated rows (which carry `reasoning_tokens` and `decoder_calls`).
    pub fn new(
        p: &ModelPlanner,
        rows: &[super::ClipMetrics],
        eval_seconds: f64,
        cfg: &crate::config::EvalConfig,
    ) -> Result<Self> {
        let s = &p.layout.spec;
        if s.variant == Variant::Text {
            return Self::text(rows, eval_seconds, cfg);
        }
        let n = s.reasoning_tokens();
        let calls = |r: &super::ClipMetrics| r.extras.get("decoder_calls").and_then(|v| v.as_u64());
        let decoder_calls = rows.first().and_then(calls).context("rows carry no decoder_calls")? as usize;
        ensure!(
            rows.iter().all(|r| calls(r) == Some(decoder_calls as u64)),
            "decoder calls differ between clips"
        );
        Ok(Cost {
            reasoning_tokens: n,
            reasoning_formula: s.reasoning_formula(),
            // Every discrete token of the layout is sampled.
            sampled_tokens: p.layout.predictions.len(),
            decoder_calls,
            eval_seconds,
            clips_per_s: rows.len() as f64 / eval_seconds.max(1e-9),
            batch_size: cfg.batch_size,
            samples: cfg.samples,
            threads: rayon::current_num_threads(),
            latency: None,
        })
    }

    /// Text CoT: the text length varies per completion, so the reasoning and sampled tokens are
    /// means (rounded) over the completions, and the decoder calls the largest per clip (each
    /// clip's own longest completion).
    fn text(rows: &[super::ClipMetrics], eval_seconds: f64, cfg: &crate::config::EvalConfig) -> Result<Self> {
        let t = crate::eval::text::TextEval::of(rows)?.context("text rows carry no text_tokens")?;
        let calls = rows.iter().filter_map(|r| r.extras.get("decoder_calls").and_then(|v| v.as_u64())).max();
        // The reasoning positions around the text: [TXT] and [/TXT].
        let markers = reasoning_tokens(Variant::Text, 0, 0, 0, 0) as f64;
        Ok(Cost {
            reasoning_tokens: (t.tokens.mean + markers).round() as usize,
            reasoning_formula: format!(
                "[TXT] + text (mean {:.1}, p75 {:.1}, max {}) + [/TXT]",
                t.tokens.mean, t.tokens.p75, t.tokens.max
            ),
            sampled_tokens: (t.tokens.mean + t.ended).round() as usize + TRAJ_LEN,
            decoder_calls: calls.context("rows carry no decoder_calls")? as usize,
            eval_seconds,
            clips_per_s: rows.len() as f64 / eval_seconds.max(1e-9),
            batch_size: cfg.batch_size,
            samples: cfg.samples,
            threads: rayon::current_num_threads(),
            latency: None,
        })
    }

    pub fn describe(&self) -> String {
        let mut s = format!(
            "cost: {} reasoning tokens per completion ({}), {} sampled tokens, {} decoder calls per clip; \
             eval {:.1} s = {:.2} clips/s (batch {} × {} samples, {} threads)\n",
            self.reasoning_tokens,
            self.reasoning_formula,
            self.sampled_tokens,
            self.decoder_calls,
            self.eval_seconds,
            self.clips_per_s,
            self.batch_size,
            self.samples,
            self.threads
        );
        if let Some(l) = &self.latency {
            s.push_str(&format!(
                "latency at batch 1, {} sample: median {:.1} ms, p90 {:.1} ms (mean {:.1} ms) over {} clips\n",
                l.samples,
                l.median_s * 1e3,
                l.p90_s * 1e3,
                l.mean_s * 1e3,
                l.clips
            ));
        }
        s
    }
}

/// Median (mean of the middle two for an even count) and nearest-rank p90 of `v`.
pub fn median_p90(v: &[f64]) -> (f64, f64) {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let med = if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) };
    let rank = ((0.9 * n as f64).ceil() as usize).clamp(1, n);
    (med, v[rank - 1])
}

/// Time one completion per clip at batch 1 on the first `n` clips (after one untimed warm-up
/// call). What App. C costs in tokens, measured in seconds on this machine.
pub fn measure_latency(p: &ModelPlanner, clips: &[Clip], n: usize, seed: u64) -> Result<Option<Latency>> {
    let n = n.min(clips.len());
    if n == 0 {
        return Ok(None);
    }
    p.plan(&clips[0], 1, &mut crate::rng::rng_for(seed, "latency-warmup", 0))?;
    let mut times = Vec::with_capacity(n);
    for (i, c) in clips[..n].iter().enumerate() {
        let mut rng = crate::rng::rng_for(seed, "latency", i as u64);
        let t = Instant::now();
        p.plan(c, 1, &mut rng)?;
        times.push(t.elapsed().as_secs_f64());
    }
    let (median_s, p90_s) = median_p90(&times);
    Ok(Some(Latency {
        clips: n,
        samples: 1,
        batch: 1,
        median_s,
        p90_s,
        mean_s: times.iter().sum::<f64>() / n as f64,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn median_and_p90() {
        assert_eq!(median_p90(&[3.0, 1.0, 2.0]), (2.0, 3.0));
        let v: Vec<f64> = (1..=20).map(f64::from).collect();
        assert_eq!(median_p90(&v), (10.5, 18.0));
        assert_eq!(median_p90(&[5.0]), (5.0, 5.0));
    }

    #[test]
    fn labels() {
        let mut r = ModelRow {
            run: "r".into(),
            step: 1,
            stage: "1".into(),
            variant: Variant::Latent,
            rl: false,
            lwm: Some(LwmSource::Pred),
            k: 5,
            b: 2,
            m: 2,
            run_seed: 0,
            temperature: 0.6,
            top_p: 0.98,
            train_steps: Some(1),
            rationale: None,
            ablation: None,
            teacher: None,
        };
        assert_eq!(r.label(), "latent (pred LWM)");
        r.lwm = Some(LwmSource::Gt);
        r.rl = true;
        assert_eq!(r.label(), "latent* + RL (GT LWM)");
        r.variant = Variant::None;
        r.lwm = None;
        r.rl = false;
        assert_eq!(r.label(), "none");
        r.variant = Variant::Latent;
        r.lwm = Some(LwmSource::Gt);
        r.ablation = Some(Ablation::Lwm0);
        assert_eq!(r.label(), "latent* (GT LWM), ablated: lwm0");
    }
}
