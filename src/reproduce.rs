//! `lcdrive reproduce`: the main job. Synthesize the benchmark, fit the codebook, pretrain the
//! LWM encoder, train every row of Table 1 (and the App.-C (K, B) sweep), evaluate each row,
//! draw the Fig.-4 pictures and write RESULTS.md — as a plan of `lcdrive` command lines, each
//! run as its own process with its log in `OUT/logs/`.
//!
//! Resumable: a step whose final artefact exists (the last checkpoint at the configured step
//! count, an `eval.json`, a manifest, a report newer than its inputs) is skipped, so a rerun after
//! a crash or Ctrl-C continues where it stopped; a training step that was cut short resumes from
//! its newest checkpoint (`--resume`). Every step's wall time goes to `OUT/timings.json`.
//!
//! On SIGINT or SIGTERM the job starts nothing new, passes SIGTERM on to the running commands
//! (a training stage finishes its step and checkpoints), waits for them and exits with
//! [`crate::interrupt::EXIT_STATUS`]. The commands also get SIGTERM if the job dies, even by
//! SIGKILL, so none outlives it; a rerun's step waits for the lock of a run directory its
//! predecessor is still checkpointing ([`STEP_LOCK_WAIT_S`]).
//!
//! An optional step may fail without stopping the job; the steps that need it are then skipped
//! and their rows reported as not run.
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Instant, SystemTime};

use anyhow::{bail, Context, Result};

use crate::config::Config;
use crate::config::{LwmSource, SeedScope};
use crate::data::Split;
use crate::eval::closed_loop::SimPlanner;
use crate::eval::model::Ablation;
use crate::eval::planner::PlannerKind;
use crate::model::privileged::PrivilegedInputs;
use crate::model::sequence::Variant;
use crate::report::input::StepTime;
use crate::report::input::Timings;

/// How a step knows it is finished.
#[derive(Debug, Clone, PartialEq)]
pub enum Done {
    /// Every file exists.
    Files(Vec<PathBuf>),
    /// The run directory holds a checkpoint at `steps`.
    Checkpoint { run: PathBuf, steps: u64 },
    /// `out` exists and is newer than every file under `inputs` named `eval.json`, and than `also`.
    NewerThan { out: PathBuf, inputs: PathBuf, also: Vec<PathBuf> },
}

fn mtime(p: &Path) -> Option<SystemTime> {
    std::fs::metadata(p).and_then(|m| m.modified()).ok()
}

impl Done {
    pub fn is_done(&self) -> Result<bool> {
        Ok(match self {
            Done::Files(fs) => fs.iter().all(|f| f.is_file()),
            Done::Checkpoint { run, steps } => {
                crate::run::checkpoint::list(run).map(|l| l.last() == Some(steps)).unwrap_or(false)
            }
            Done::NewerThan { out, inputs, also } => {
                let Some(t) = mtime(out) else { return Ok(false) };
                let evals = if inputs.exists() {
                    crate::eval::find_eval_files(std::slice::from_ref(inputs))?
                } else {
                    vec![]
                };
                evals.iter().chain(also).all(|f| mtime(f).is_none_or(|m| m <= t))
            }
        })
    }
}

/// One step of the job: one or several `lcdrive` command lines (several: eval shards, run side
/// by side, each taking one of the job's process slots).
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// Unique, path-like (`seed0/s0-none`); its log is `OUT/logs/<name>.log`.
    pub name: String,
    /// The stage it belongs to, for the per-stage times (`stage 0`, `eval`, …).
    pub group: String,
    pub commands: Vec<Vec<String>>,
    pub done: Done,
    /// May fail without failing the job.
    pub optional: bool,
    /// Steps that must have succeeded (or been done) before this one runs.
    pub needs: Vec<String>,
    /// Run again whenever an earlier step ran in this invocation (the pictures and the report,
    /// which read every row and the timings).
    pub refresh: bool,
    /// Expected seconds when no earlier invocation recorded this step's time: only the ratios
    /// matter, to order ready steps by the longest chain they start ([`critical_path`]).
    pub estimate_s: f64,
}

/// Seconds per optimiser step of each training stage, and per evaluation, measured on the demo
/// config (2-core machine, two processes side by side); other steps count 1 s.
const EST_STEP_S: [f64; 3] = [0.2, 0.55, 2.0];
/// The same for a privileged planner's step (the agent-aware one; the ego-only one is 10× faster).
const EST_PRIVILEGED_STEP_S: f64 = 0.06;
const EST_EVAL_S: f64 = 20.0;
/// A closed-loop run of a model row over the val split (a reference driver: a tenth of it).
const EST_SIM_S: f64 = 60.0;

/// Per step, the expected seconds of the longest chain of steps that starts with it: its own
/// time plus the longest chain among the steps that need it. `steps` is in plan order (every
/// step's needs come earlier), `secs` the expected time of each.
pub fn critical_path(steps: &[Step], secs: &[f64]) -> Vec<f64> {
    let mut chain = secs.to_vec();
    for i in (0..steps.len()).rev() {
        for need in &steps[i].needs {
            if let Some(j) = steps[..i].iter().position(|s| &s.name == need) {
                chain[j] = chain[j].max(secs[j] + chain[i]);
            }
        }
    }
    chain
}

/// Step indices by descending critical path, plan order among equals.
fn by_critical_path(chain: &[f64]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..chain.len()).collect();
    order.sort_by(|&a, &b| chain[b].total_cmp(&chain[a]).then(a.cmp(&b)));
    order
}

/// The inputs of a job: the config file, the user's overrides, where everything goes.
pub struct JobArgs<'a> {
    pub config_path: &'a Path,
    /// `--set` overrides (and `seed=N` from `--seed`) applied to every step.
    pub sets: &'a [String],
    pub out: &'a Path,
}

fn s(x: impl AsRef<std::ffi::OsStr>) -> String {
    x.as_ref().to_string_lossy().into_owned()
}

/// Builds the command lines of the plan.
struct Planner<'a> {
    a: &'a JobArgs<'a>,
    cfg: &'a Config,
    steps: Vec<Step>,
    /// The benchmark, codebook and LWM encoder the steps being planned use.
    inputs: SeedInputs,
}

/// One seed's benchmark, codebook, pretrained LWM encoder and pretrained ViT: the steps that
/// make them and where they are. The master seed's are `OUT/data`, `OUT/codebook.safetensors`,
/// `OUT/lwm`, `OUT/vit`; with `reproduce.seed_scope = "all"` every other seed has its own under
/// `OUT/seed<N>/`.
#[derive(Clone, Default)]
struct SeedInputs {
    synth: String,
    codebook: String,
    lwm: String,
    vit: String,
    data: PathBuf,
    codebook_file: PathBuf,
    lwm_dir: PathBuf,
    vit_dir: PathBuf,
}

impl Planner<'_> {
    /// Where the final rows are evaluated: the held-out test split (val only for a config
    /// without one); training and tuning read train and val.
    fn eval_split(&self) -> Split {
        if self.cfg.data.test_clips > 0 {
            Split::Test
        } else {
            Split::Val
        }
    }

    /// `lcdrive <cmd>` with the seed's config arguments, reading the seed's benchmark at the
    /// evaluation split (the start of every evaluation and closed-loop command).
    fn on_eval_split(&self, cmd: &str, seed: u64, extra: &[String]) -> Vec<String> {
        let mut c = vec![cmd.to_string()];
        c.extend(self.cfg_args(Some(seed), extra));
        c.extend(["--data".into(), s(&self.inputs.data), "--split".into(), self.eval_split().name().into()]);
        c
    }

    fn out(&self, rel: &str) -> PathBuf {
        self.a.out.join(rel)
    }

    /// `--config FILE --set … [--seed N] [--set extra…]`.
    fn cfg_args(&self, seed: Option<u64>, extra: &[String]) -> Vec<String> {
        let mut v = vec!["--config".into(), s(self.a.config_path)];
        for x in self.a.sets.iter().chain(extra) {
            v.push("--set".into());
            v.push(x.clone());
        }
        if let Some(seed) = seed {
            v.extend(["--seed".into(), seed.to_string()]);
        }
        v
    }

    fn push(&mut self, name: &str, group: &str, commands: Vec<Vec<String>>, done: Done, needs: &[&str]) {
        self.steps.push(Step {
            name: name.into(),
            group: group.into(),
            commands,
            done,
            optional: false,
            needs: needs.iter().map(|x| x.to_string()).collect(),
            refresh: false,
            estimate_s: if group == "eval" { EST_EVAL_S } else { 1.0 },
        });
    }

    fn steps_of(&self, stage: u8, extra: &[String]) -> Result<u64> {
        let mut sets = self.a.sets.to_vec();
        sets.extend_from_slice(extra);
        let c = Config::load(Some(self.a.config_path), &sets)?;
        Ok(match stage {
            0 => c.train.stage0.steps,
            1 => c.train.stage1.steps,
            _ => c.train.stage2.steps,
        } as u64)
    }

    /// A training step: `train stageS [--variant V] [--init RUN]` into `run`.
    #[allow(clippy::too_many_arguments)]
    fn train(
        &mut self,
        name: &str,
        stage: u8,
        variant: Variant,
        seed: u64,
        init: Option<&str>,
        extra: &[String],
        needs: &[&str],
    ) -> Result<()> {
        let run = self.out(name);
        let mut c = vec!["train".into(), format!("stage{stage}")];
        if stage != 1 {
            // Stage 1 trains only `latent`.
            c.extend(["--variant".into(), variant.name().into()]);
        }
        c.extend(self.cfg_args(Some(seed), extra));
        c.extend([
            "--data".into(),
            s(&self.inputs.data),
            "--codebook".into(),
            s(&self.inputs.codebook_file),
            "--out".into(),
            s(&run),
            "--resume".into(),
        ]);
        if stage < 2 {
            c.extend(["--lwm-dir".into(), s(&self.inputs.lwm_dir)]);
        }
        if stage == 0 && init.is_none() {
            c.extend(["--vit-dir".into(), s(&self.inputs.vit_dir)]);
        }
        if let Some(i) = init {
            c.extend(["--init".into(), s(self.out(i))]);
        }
        let steps = self.steps_of(stage, extra)?;
        let group = format!("stage {stage}");
        self.push(name, &group, vec![c], Done::Checkpoint { run, steps }, needs);
        self.steps.last_mut().expect("pushed").estimate_s = steps as f64 * EST_STEP_S[stage.min(2) as usize];
        Ok(())
    }

    /// A privileged reference planner reading `inputs`, trained with `[train.stage0]` into `name`.
    fn train_privileged(&mut self, name: &str, inputs: PrivilegedInputs, seed: u64) -> Result<()> {
        let run = self.out(name);
        let mut c = vec!["train".into(), "privileged".into(), "--inputs".into(), inputs.name()];
        c.extend(self.cfg_args(Some(seed), &[]));
        c.extend(["--data".into(), s(&self.inputs.data), "--out".into(), s(&run), "--resume".into()]);
        let steps = self.steps_of(0, &[])?;
        let synth = self.inputs.synth.clone();
        self.push(name, "privileged", vec![c], Done::Checkpoint { run, steps }, &[&synth]);
        self.steps.last_mut().expect("pushed").estimate_s = steps as f64 * EST_PRIVILEGED_STEP_S;
        Ok(())
    }

    /// A privileged planner's evaluation into `eval/<name>/`: one process (it is fast, and has no
    /// LWM source or latency to time).
    fn eval_privileged(&mut self, name: &str, run: &str, seed: u64) {
        let out = self.out(&format!("eval/{name}"));
        let mut c = self.on_eval_split("eval", seed, &[]);
        c.extend([
            "--planner".into(),
            PlannerKind::Model.name(),
            "--run".into(),
            s(self.out(run)),
            "--out".into(),
            s(&out),
        ]);
        self.push(&format!("eval/{name}"), "eval", vec![c], Done::Files(vec![out.join("eval.json")]), &[run]);
    }

    /// A model evaluation of run `run` with `lwm` (pred | gt) into `eval/<name>/`.
    fn eval_model(&mut self, name: &str, run: &str, lwm: LwmSource, seed: u64, extra: &[String]) {
        self.eval_model_with(name, run, lwm, seed, extra, None)
    }

    /// [`Self::eval_model`] under a usage ablation (not timed: its latency is the row's).
    fn eval_model_with(
        &mut self,
        name: &str,
        run: &str,
        lwm: LwmSource,
        seed: u64,
        extra: &[String],
        ablate: Option<Ablation>,
    ) {
        let r = &self.cfg.reproduce;
        let n = r.eval_shards;
        let dir = self.out(&format!("eval/{name}"));
        let mut cmds = Vec::new();
        let mut files = Vec::new();
        for i in 0..n {
            let out = if n == 1 { dir.clone() } else { dir.join(format!("shard{i}")) };
            let mut c = self.on_eval_split("eval", seed, extra);
            c.extend([
                "--planner".into(),
                PlannerKind::Model.name(),
                "--run".into(),
                s(self.out(run)),
                "--lwm".into(),
                lwm.name(),
                "--out".into(),
                s(&out),
                // Latency is timed once per row (the first shard), at batch 1.
                "--latency".into(),
                if i == 0 && ablate.is_none() { r.latency_clips.to_string() } else { "0".into() },
            ]);
            if let Some(a) = ablate {
                c.extend(["--ablate".into(), a.name()]);
            }
            if n > 1 {
                c.extend(["--shard".into(), format!("{i}/{n}")]);
            }
            files.push(out.join("eval.json"));
            cmds.push(c);
        }
        self.push(&format!("eval/{name}"), "eval", cmds, Done::Files(files), &[run]);
    }

    /// A closed-loop run into `sim/<name>/`: `planner`, or model run `run` with `lwm`.
    fn sim(
        &mut self,
        name: &str,
        planner: SimPlanner,
        run: Option<(&str, LwmSource)>,
        seed: u64,
        extra: &[String],
    ) {
        let out = self.out(&format!("sim/{name}"));
        let mut c = self.on_eval_split("sim", seed, extra);
        c.extend(["--planner".into(), planner.name(), "--out".into(), s(&out)]);
        let needs = match run {
            Some((r, lwm)) => {
                c.extend(["--run".into(), s(self.out(r)), "--lwm".into(), lwm.name()]);
                r.to_string()
            }
            None => self.inputs.synth.clone(),
        };
        let needs = [needs.as_str()];
        self.push(
            &format!("sim/{name}"),
            "closed loop",
            vec![c],
            Done::Files(vec![out.join("closed_loop.json")]),
            &needs,
        );
        self.steps.last_mut().expect("pushed").estimate_s =
            if run.is_some() { EST_SIM_S } else { EST_SIM_S / 10.0 };
    }

    /// Push the steps that make `seed`'s benchmark, codebook and LWM encoder (`None`: the master
    /// seed's, at the top of OUT) and return them.
    fn seed_inputs(&mut self, seed: Option<u64>) -> SeedInputs {
        let dir = seed.map(|n| format!("seed{n}/")).unwrap_or_default();
        let step = |x: &str| format!("{dir}{x}");
        let inputs = SeedInputs {
            synth: step("synth"),
            codebook: step("codebook"),
            lwm: step("lwm"),
            vit: step("vit"),
            data: self.out(&format!("{dir}data")),
            codebook_file: self.out(&format!("{dir}codebook.safetensors")),
            lwm_dir: self.out(&format!("{dir}lwm")),
            vit_dir: self.out(&format!("{dir}vit")),
        };
        let (data, cb, lwm) = (&inputs.data, &inputs.codebook_file, &inputs.lwm_dir);
        let mut c = vec!["data".into(), "synth".into()];
        c.extend(self.cfg_args(seed, &[]));
        c.extend(["--out".into(), s(data)]);
        self.push(&inputs.synth, "synth", vec![c], Done::Files(vec![data.join("manifest.json")]), &[]);
        let mut c = vec!["codebook".into(), "fit".into()];
        c.extend(self.cfg_args(seed, &[]));
        c.extend(["--data".into(), s(data), "--out-file".into(), s(cb)]);
        self.push(&inputs.codebook, "codebook", vec![c], Done::Files(vec![cb.clone()]), &[&inputs.synth]);
        let mut c = vec!["train".into(), "lwm".into()];
        c.extend(self.cfg_args(seed, &[]));
        c.extend(["--data".into(), s(data), "--out".into(), s(lwm), "--resume".into()]);
        let done = Done::Files(vec![lwm.join("pretrain_report.json")]);
        self.push(&inputs.lwm, "lwm pretrain", vec![c], done, &[&inputs.synth]);
        let vit = &inputs.vit_dir;
        let mut c = vec!["train".into(), "vit".into()];
        c.extend(self.cfg_args(seed, &[]));
        c.extend(["--data".into(), s(data), "--out".into(), s(vit), "--resume".into()]);
        let done = Done::Files(vec![vit.join("pretrain_report.json")]);
        self.push(&inputs.vit, "vit pretrain", vec![c], done, &[&inputs.synth]);
        inputs
    }
}

/// `--set` values that give `[train.stage0]` the schedule of `stage1` (a Stage-0 run continued
/// with `--init` for Stage 1's steps).
fn continued_schedule(stage1: &crate::config::RunConfig) -> Vec<String> {
    let st = stage1;
    [
        ("steps", st.steps.to_string()),
        ("batch", st.batch.to_string()),
        ("accum", st.accum.to_string()),
        ("lr", format!("{:e}", st.lr)),
        ("warmup", st.warmup.to_string()),
        ("min_lr_ratio", st.min_lr_ratio.to_string()),
        ("weight_decay", st.weight_decay.to_string()),
        ("grad_clip", st.grad_clip.to_string()),
        ("log_every", st.log_every.to_string()),
        ("val_every", st.val_every.to_string()),
        ("checkpoint_every", st.checkpoint_every.to_string()),
    ]
    .iter()
    .map(|(k, v)| format!("train.stage0.{k}={v}"))
    .collect()
}

/// The whole plan, in execution order.
/// Stage-0 steps after which None has trained on as many decoder tokens as Latent CoT over its
/// Stage 0 (LWM0-only*) and Stage 1: a latent sequence also carries the proposal and LWM
/// tokens, so matched steps are not matched tokens.
pub fn tokens_matched_steps(cfg: &Config) -> usize {
    let images = crate::world::synth::CAMERAS * cfg.camera.frames;
    let spec = crate::run::spec(cfg, cfg.codebook.k, images, (cfg.camera.height, cfg.camera.width));
    let len = |v: Variant| spec.layout_spec(v, 0).build(&spec.vocab()).len() as f64;
    let clips = |st: &crate::config::RunConfig| (st.steps * st.batch * st.accum) as f64;
    let (s0, s1) = (&cfg.train.stage0, &cfg.train.stage1);
    let latent = clips(s0) * len(Variant::Lwm0) + clips(s1) * len(Variant::Latent);
    (latent / ((s0.batch * s0.accum) as f64 * len(Variant::None))).ceil() as usize
}

pub fn plan(cfg: &Config, a: &JobArgs) -> Result<Vec<Step>> {
    let mut p = Planner { a, cfg, steps: Vec::new(), inputs: SeedInputs::default() };
    let base = cfg.seed;
    let master = p.seed_inputs(None);
    p.inputs = master.clone();
    let data = master.data.clone();
    let cb = master.codebook_file.clone();
    for kind in PlannerKind::REFERENCES {
        let planner = kind.name();
        let extra = match kind {
            PlannerKind::CodebookGt => vec!["--codebook".to_string(), s(&cb)],
            _ => vec![],
        };
        let out = p.out(&format!("eval/ref/{planner}"));
        let mut c = vec!["eval".into()];
        c.extend(p.cfg_args(None, &[]));
        c.extend(["--data".into(), s(&data), "--split".into(), p.eval_split().name().into()]);
        c.extend(["--planner".into(), planner.clone(), "--out".into(), s(&out)]);
        c.extend(extra);
        p.push(
            &format!("eval/ref/{planner}"),
            "eval",
            vec![c],
            Done::Files(vec![out.join("eval.json")]),
            &["codebook"],
        );
    }
    let (k, b) = (cfg.vla.k, cfg.vla.b);
    // The baselines at the reasoning rows' budget: their Stage-0 model trained on for Stage 1's
    // steps under Stage 1's schedule (the optimiser restarted as Stage 1 restarts it), without
    // reasoning — the reasoning rows' chain with only the reasoning taken out.
    let matched = continued_schedule(&cfg.train.stage1);
    // A row with no Stage-0 run of its own trains from scratch for Stage 0 + Stage 1's steps.
    let matched_scratch = [format!("train.stage0.steps={}", cfg.train.stage0.steps + cfg.train.stage1.steps)];
    for i in 0..cfg.reproduce.seeds as u64 {
        let seed = base + i;
        let first = i == 0;
        let d = format!("seed{seed}");
        let r = |x: &str| format!("{d}/{x}");
        // A seed is a whole replicate (its own benchmark, codebook and LWM encoder) unless
        // `seed_scope = "training"` shares the master seed's.
        p.inputs = if first || cfg.reproduce.seed_scope == SeedScope::Training {
            master.clone()
        } else {
            p.seed_inputs(Some(seed))
        };
        let (codebook, lwm, vit) = (p.inputs.codebook.clone(), p.inputs.lwm.clone(), p.inputs.vit.clone());
        let pre: &[&str] = &[&codebook, &lwm, &vit];
        p.train(&r("s0-none"), 0, Variant::None, seed, None, &[], pre)?;
        p.train(&r("s0-lwm0"), 0, Variant::Lwm0, seed, None, &[], pre)?;
        p.train(&r("s1-latent"), 1, Variant::Latent, seed, Some(&r("s0-lwm0")), &[], &[&r("s0-lwm0")])?;
        p.train(&r("s2-latent"), 2, Variant::Latent, seed, Some(&r("s1-latent")), &[], &[&r("s1-latent")])?;
        p.eval_model(&r("none"), &r("s0-none"), LwmSource::Pred, seed, &[]);
        p.eval_model(&r("latent-pred"), &r("s1-latent"), LwmSource::Pred, seed, &[]);
        p.eval_model(&r("lcdrive-pred"), &r("s2-latent"), LwmSource::Pred, seed, &[]);
        if cfg.reproduce.matched_baselines {
            let base = r("s0-none");
            p.train(&r("s0-none-matched"), 0, Variant::None, seed, Some(&base), &matched, &[&base])?;
            p.eval_model(&r("none-matched"), &r("s0-none-matched"), LwmSource::Pred, seed, &matched);
        }
        if first && cfg.reproduce.tokens_matched_baseline {
            let tokens = [format!("train.stage0.steps={}", tokens_matched_steps(cfg))];
            p.train(&r("s0-none-tokens"), 0, Variant::None, seed, None, &tokens, pre)?;
            p.eval_model(&r("none-tokens"), &r("s0-none-tokens"), LwmSource::Pred, seed, &tokens);
        }
        // What knowing the world is worth: the privileged reference planners at None's budget.
        for inputs in [PrivilegedInputs::Ego, PrivilegedInputs::EgoAgents] {
            let name = format!("privileged-{}", inputs.name());
            p.train_privileged(&r(&name), inputs, seed)?;
            p.eval_privileged(&r(&name), &r(&name), seed);
        }
        // LWM0-only* at None's steps: the world-model check compares them per seed.
        p.eval_model(&r("lwm0-gt"), &r("s0-lwm0"), LwmSource::Gt, seed, &[]);
        // The oracle rows and the rest of Table 1, every seed.
        let gt_rl = ["grpo.lwm=gt".to_string()];
        p.train(&r("s2-lwm0"), 2, Variant::Lwm0, seed, Some(&r("s0-lwm0")), &gt_rl, &[&r("s0-lwm0")])?;
        p.eval_model(&r("lwm0-rl-gt"), &r("s2-lwm0"), LwmSource::Gt, seed, &[]);
        if cfg.reproduce.matched_baselines {
            let base = r("s0-lwm0");
            p.train(&r("s0-lwm0-matched"), 0, Variant::Lwm0, seed, Some(&base), &matched, &[&base])?;
            p.eval_model(&r("lwm0-matched-gt"), &r("s0-lwm0-matched"), LwmSource::Gt, seed, &matched);
        }
        p.eval_model(&r("latent-gt"), &r("s1-latent"), LwmSource::Gt, seed, &[]);
        if cfg.reproduce.usage_ablations {
            // Does the action read its reasoning: the same row, its reasoning rewritten.
            for ab in Ablation::ALL {
                let name = r(&format!("latent-gt-ablate-{}", ab.name()));
                p.eval_model_with(&name, &r("s1-latent"), LwmSource::Gt, seed, &[], Some(ab));
            }
        }
        // Latent CoT* + RL: its own GRPO run on GT-LWM rollouts, the regime of LWM0-only* + RL,
        // so the two sides of the RL-gain claim are trained alike.
        p.train(
            &r("s2-latent-gt"),
            2,
            Variant::Latent,
            seed,
            Some(&r("s1-latent")),
            &gt_rl,
            &[&r("s1-latent")],
        )?;
        p.eval_model(&r("latent-rl-gt"), &r("s2-latent-gt"), LwmSource::Gt, seed, &[]);
        // Text CoT: a BPE on the seed's train rationales, Stage 0 on text + actions (same backbone).
        let dir = p.inputs.synth.strip_suffix("synth").unwrap_or_default().to_string();
        let synth = p.inputs.synth.clone();
        let tok_seed = if dir.is_empty() { None } else { Some(seed) };
        let text_tokenizer = |p: &mut Planner, name: &str, extra: &[String]| -> (String, String) {
            let (step, tok) = (format!("{dir}{name}"), p.out(&format!("{dir}{name}.json")));
            let mut c = vec!["text-tokenizer".into(), "fit".into()];
            c.extend(p.cfg_args(tok_seed, extra));
            c.extend(["--data".into(), s(&p.inputs.data), "--out-file".into(), s(&tok)]);
            p.push(&step, "text", vec![c], Done::Files(vec![tok.clone()]), &[&synth]);
            (step, s(&tok))
        };
        let (tok_step, tok) = text_tokenizer(&mut p, "text-tokenizer", &[]);
        let text = [format!("text.tokenizer={tok}")];
        // At Stage 0's steps (Table 1's unmatched reference), and trained on as the matched
        // rows are (the claims' text comparisons).
        p.train(&r("s0-text"), 0, Variant::Text, seed, None, &text, &[&codebook, &lwm, &vit, &tok_step])?;
        if first || !cfg.reproduce.matched_baselines {
            p.eval_model(&r("text"), &r("s0-text"), LwmSource::Pred, seed, &text);
        }
        if cfg.reproduce.matched_baselines {
            let extra: Vec<String> = text.iter().chain(&matched).cloned().collect();
            let base = r("s0-text");
            p.train(&r("s0-text-matched"), 0, Variant::Text, seed, Some(&base), &extra, &[&base])?;
            p.eval_model(&r("text-matched"), &r("s0-text-matched"), LwmSource::Pred, seed, &extra);
        }
        if cfg.reproduce.observable_text {
            // The same at the matched budget, taught only what each clip shows at t0.
            let obs = vec!["text.rationale=observable".to_string()];
            let (otok_step, otok) = text_tokenizer(&mut p, "text-tokenizer-observable", &obs);
            let extra: Vec<String> = [format!("text.tokenizer={otok}")]
                .iter()
                .chain(&obs)
                .chain(&matched_scratch)
                .cloned()
                .collect();
            p.train(
                &r("s0-text-observable"),
                0,
                Variant::Text,
                seed,
                None,
                &extra,
                &[&codebook, &lwm, &vit, &otok_step],
            )?;
            p.eval_model(&r("text-observable"), &r("s0-text-observable"), LwmSource::Pred, seed, &extra);
        }
        if !first {
            continue;
        }
        // App. C: Stage 1 at other (K, B), from the same Stage-0 model (the proposal bank holds
        // B samples per clip; K only slices it), evaluated with GT LWM, no RL.
        for &[kk, bb] in &cfg.reproduce.kb_sweep {
            if (kk, bb) == (k, b) {
                continue;
            }
            let extra = vec![format!("vla.k={kk}"), format!("vla.b={bb}")];
            let name = r(&format!("s1-latent-k{kk}b{bb}"));
            // With the main B the bank of `s1-latent` is reused: wait for it rather than build it twice.
            let main = r("s1-latent");
            let needs: &[&str] = if bb == b { &[&r("s0-lwm0"), &main] } else { &[&r("s0-lwm0")] };
            p.train(&name, 1, Variant::Latent, seed, Some(&r("s0-lwm0")), &extra, needs)?;
            p.eval_model(&r(&format!("latent-k{kk}b{bb}-gt")), &name, LwmSource::Gt, seed, &extra);
        }
        // Closed loop (first seed): the reference drivers and every headline row drive the
        // evaluation split's clips. A latent row's GT LWM needs future boxes a closed-loop run does not have, so the
        // starred latent rows are left out; LWM0-only* reads LWM_0, which the past gives.
        if cfg.reproduce.closed_loop {
            for planner in [SimPlanner::Expert, SimPlanner::GtReplay, SimPlanner::ConstantVelocity] {
                p.sim(&format!("ref/{}", planner.name()), planner, None, seed, &[]);
            }
            // NAVSIM's ego-status MLP: the privileged planner on the ego history alone.
            let mlp = r(&format!("privileged-{}", PrivilegedInputs::Ego.name()));
            p.sim(&mlp, SimPlanner::Model, Some((&mlp, LwmSource::Pred)), seed, &[]);
            let mut rows = vec![
                ("none", "s0-none", LwmSource::Pred, vec![]),
                ("lwm0-gt", "s0-lwm0", LwmSource::Gt, vec![]),
                ("latent-pred", "s1-latent", LwmSource::Pred, vec![]),
                ("lcdrive-pred", "s2-latent", LwmSource::Pred, vec![]),
                ("text", "s0-text", LwmSource::Pred, text.to_vec()),
            ];
            if cfg.reproduce.matched_baselines {
                rows.push(("none-matched", "s0-none-matched", LwmSource::Pred, matched.to_vec()));
                rows.push(("lwm0-matched-gt", "s0-lwm0-matched", LwmSource::Gt, matched.to_vec()));
            }
            for (name, run, lwm, extra) in rows {
                p.sim(&r(name), SimPlanner::Model, Some((&r(run), lwm)), seed, &extra);
            }
        }
    }
    let figures = p.out("results");
    let fig4 = figures.join("fig4");
    let lcdrive_eval = p.out(&format!("eval/seed{base}/lcdrive-pred"));
    let mut c = vec!["viz".into(), "eval".into(), s(&lcdrive_eval), "--data".into(), s(&data)];
    c.extend(["--split".into(), p.eval_split().name().into()]);
    c.extend(["--out".into(), s(&fig4), "--per-scenario".into(), cfg.reproduce.viz_per_scenario.to_string()]);
    let lcd_name = format!("eval/seed{base}/lcdrive-pred");
    p.push(
        "viz",
        "report",
        vec![c],
        Done::NewerThan { out: fig4.join("index.md"), inputs: lcdrive_eval, also: vec![] },
        &[&lcd_name],
    );
    p.steps.last_mut().expect("pushed").refresh = true;
    let lcdrive_sim = p.out(&format!("sim/seed{base}/lcdrive-pred"));
    if cfg.reproduce.closed_loop {
        let rollouts = figures.join("closed-loop");
        let mut c = vec!["viz".into(), "sim".into(), s(&lcdrive_sim), "--data".into(), s(&data)];
        c.extend([
            "--out".into(),
            s(&rollouts),
            "--per-scenario".into(),
            cfg.reproduce.viz_per_scenario.to_string(),
        ]);
        let needs = format!("sim/seed{base}/lcdrive-pred");
        let also = vec![lcdrive_sim.join("closed_loop.json")];
        let done = Done::NewerThan { out: rollouts.join("index.md"), inputs: lcdrive_sim, also };
        p.push("viz-closed-loop", "report", vec![c], done, &[&needs]);
        p.steps.last_mut().expect("pushed").refresh = true;
    }
    let results = p.out("RESULTS.md");
    let mut c = vec!["report".into()];
    c.extend(p.cfg_args(None, &[]));
    c.extend(["--out".into(), s(p.a.out), "--timings".into(), s(p.out("timings.json")), s(p.out("eval"))]);
    let sims: Vec<PathBuf> = p
        .steps
        .iter()
        .filter(|st| st.group == "closed loop")
        .flat_map(|st| match &st.done {
            Done::Files(f) => f.clone(),
            _ => vec![],
        })
        .collect();
    if !sims.is_empty() {
        c.push(s(p.out("sim")));
    }
    let done = Done::NewerThan { out: results, inputs: p.out("eval"), also: sims };
    p.push("report", "report", vec![c], done, &[]);
    p.steps.last_mut().expect("pushed").refresh = true;
    Ok(p.steps)
}

/// How long a step waits for its `--out` to be free ([`crate::lock::WAIT_ENV`]): the same step of
/// a job that was killed may still be writing its checkpoint.
const STEP_LOCK_WAIT_S: u64 = 300;

/// Run one step's command lines (side by side when several) with output to `log`.
fn run_commands(exe: &Path, st: &Step, log: &Path, threads: usize) -> Result<()> {
    std::fs::create_dir_all(log.parent().expect("log has a parent"))?;
    let mut children = Vec::new();
    for (i, args) in st.commands.iter().enumerate() {
        let path =
            if st.commands.len() == 1 { log.to_path_buf() } else { log.with_extension(format!("{i}.log")) };
        let f = std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut cmd = Command::new(exe);
        cmd.args(args).stdout(f.try_clone()?).stderr(f);
        cmd.env("RAYON_NUM_THREADS", threads.to_string());
        if std::env::var_os(crate::lock::WAIT_ENV).is_none() {
            cmd.env(crate::lock::WAIT_ENV, STEP_LOCK_WAIT_S.to_string());
        }
        crate::interrupt::stop_with_parent(&mut cmd);
        let child = cmd.spawn().with_context(|| format!("starting {}", exe.display()))?;
        children.push((child, path, args));
    }
    let mut failed = Vec::new();
    for (mut child, path, args) in children {
        let status = crate::interrupt::wait_passing_on(&mut child)?;
        if !status.success() {
            let text = std::fs::read_to_string(&path).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(8).collect::<Vec<_>>().into_iter().rev().collect();
            failed.push(format!(
                "`lcdrive {}` exited with {status} (log {}):\n{}",
                args.join(" "),
                path.display(),
                tail.join("\n")
            ));
        }
    }
    if !failed.is_empty() {
        bail!("{}", failed.join("\n"));
    }
    Ok(())
}

/// What one call of [`run`] did per step.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    pub name: String,
    pub status: String,
    pub seconds: f64,
}

/// Processes side by side: `reproduce.jobs`, 0 = one per core.
fn job_slots(cfg: &Config) -> usize {
    match cfg.reproduce.jobs {
        0 => std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        n => n,
    }
}

/// Run the plan with the `lcdrive` binary `exe`, up to `reproduce.jobs` processes at a time: a
/// step starts once every step it needs has succeeded (the pictures and the report once every
/// earlier step has finished); among ready steps, the one that starts the longest remaining
/// chain goes first (step times from the last invocation's `timings.json`, else the plan's
/// estimates), so the cores stay busy until the last chain. `progress` receives one line per
/// step.
pub fn run(exe: &Path, cfg: &Config, a: &JobArgs, progress: &mut dyn FnMut(&str)) -> Result<Vec<Outcome>> {
    let steps = plan(cfg, a)?;
    for (i, st) in steps.iter().enumerate() {
        for need in &st.needs {
            if !steps[..i].iter().any(|e| &e.name == need) {
                bail!("plan: step {} needs {need}, which is not an earlier step", st.name);
            }
        }
    }
    std::fs::create_dir_all(a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let tpath = a.out.join("timings.json");
    let old = if tpath.exists() { Timings::read(&tpath)? } else { Timings::default() };
    let slots = job_slots(cfg);
    // The pool this job runs on: `--threads`, else RAYON_NUM_THREADS, else one per core.
    let threads = rayon::current_num_threads();
    let secs: Vec<f64> = steps
        .iter()
        .map(|st| {
            let ran = old.steps.iter().find(|o| o.name == st.name && o.status == "ran");
            ran.map(|o| o.seconds).unwrap_or(st.estimate_s)
        })
        .collect();
    let order = by_critical_path(&critical_path(&steps, &secs));
    // Fixed per process (not per moment), so a step's numerics do not depend on what ran beside it.
    let per_process = |st: &Step| (threads / slots.max(st.commands.len())).max(1);
    let n = steps.len();
    // Per step: None = not finished; Some(time) once it has a status.
    let mut results: Vec<Option<StepTime>> = vec![None; n];
    let mut started = vec![false; n];
    let mut ok: Vec<String> = Vec::new();
    let mut ran_any = false;
    let mut failure: Option<anyhow::Error> = None;
    let t_job = Instant::now();
    let (tx, rx) = std::sync::mpsc::channel::<(usize, Result<()>, f64)>();
    let mut busy = 0usize;
    // Steps a stop request ended before they finished.
    let mut stopped: Vec<&str> = Vec::new();
    let _catch = crate::interrupt::Catch::install()?;
    let write_timings = |results: &[Option<StepTime>], wall: f64| -> Result<()> {
        // Steps not reached yet keep their earlier entries, so the file always lists the plan.
        let steps: Vec<StepTime> = steps
            .iter()
            .zip(results)
            .filter_map(|(st, r)| r.clone().or_else(|| old.steps.iter().find(|o| o.name == st.name).cloned()))
            .collect();
        Timings { steps, wall_seconds: old.wall_seconds + wall }.write(&tpath)
    };
    let mut finish =
        |i: usize, status: String, seconds: f64, results: &mut Vec<Option<StepTime>>| -> Result<()> {
            let st = &steps[i];
            progress(&format!("[{:>2}/{}] {}: {status} ({seconds:.1} s)", i + 1, n, st.name));
            results[i] = Some(StepTime { name: st.name.clone(), group: st.group.clone(), seconds, status });
            // Only invocations that did work add to the wall time (a rerun that skips everything
            // leaves the file, and so the report, untouched).
            let worked =
                results.iter().flatten().any(|r| r.status == "ran" || r.status.starts_with("unavailable"));
            write_timings(results, if worked { t_job.elapsed().as_secs_f64() } else { 0.0 })
        };
    std::thread::scope(|scope| -> Result<()> {
        loop {
            // Start (or settle without running) every step that can go now, longest chain first.
            let mut progressed = true;
            while progressed && failure.is_none() && crate::interrupt::pending().is_none() {
                progressed = false;
                for &i in &order {
                    if started[i] {
                        continue;
                    }
                    let st = &steps[i];
                    let earlier_pending =
                        started[..i].iter().zip(&results[..i]).any(|(&s, r)| !s || r.is_none());
                    if st.refresh && earlier_pending {
                        continue;
                    }
                    let finished = |name: &String| {
                        steps.iter().zip(&results).any(|(s, r)| &s.name == name && r.is_some())
                    };
                    if !st.needs.iter().all(finished) {
                        continue;
                    }
                    let missing: Vec<&str> =
                        st.needs.iter().filter(|x| !ok.contains(x)).map(|x| x.as_str()).collect();
                    if !missing.is_empty() {
                        started[i] = true;
                        finish(i, format!("skipped: needs {}", missing.join(", ")), 0.0, &mut results)?;
                        progressed = true;
                        continue;
                    }
                    if st.done.is_done()? && !(st.refresh && ran_any) {
                        started[i] = true;
                        ok.push(st.name.clone());
                        let prev = old.steps.iter().find(|t| t.name == st.name).map(|p| p.seconds);
                        finish(i, "done earlier".into(), prev.unwrap_or(0.0), &mut results)?;
                        progressed = true;
                        continue;
                    }
                    let need = st.commands.len().min(slots).max(1);
                    // A step wider than the free slots waits, unless nothing runs (it could never start).
                    if busy > 0 && busy + need > slots {
                        continue;
                    }
                    started[i] = true;
                    busy += need;
                    let log = a.out.join("logs").join(format!("{}.log", st.name));
                    let tx = tx.clone();
                    let threads = per_process(st);
                    scope.spawn(move || {
                        let t = Instant::now();
                        let r = run_commands(exe, st, &log, threads);
                        let _ = tx.send((i, r, t.elapsed().as_secs_f64()));
                    });
                    progressed = true;
                }
            }
            if busy == 0 {
                return Ok(());
            }
            let (i, r, secs) = rx.recv().expect("a running step reports back");
            let st = &steps[i];
            busy -= st.commands.len().min(slots).max(1);
            if r.is_err() && crate::interrupt::pending().is_some() {
                stopped.push(&st.name);
                continue;
            }
            match r.and_then(|()| match st.done.is_done()? {
                true => Ok(()),
                false => bail!("step {}: finished but its artefact is missing ({:?})", st.name, st.done),
            }) {
                Ok(()) => {
                    ok.push(st.name.clone());
                    ran_any = true;
                    finish(i, "ran".into(), secs, &mut results)?;
                }
                Err(e) if st.optional => {
                    let first = format!("{e:#}");
                    let why = first.lines().last().unwrap_or("").trim().to_string();
                    finish(i, format!("unavailable: {why}"), secs, &mut results)?;
                }
                // Let the running steps finish (their work is kept), start nothing new.
                Err(e) => {
                    failure.get_or_insert(e.context(format!("step {} failed", st.name)));
                }
            }
        }
    })?;
    let signal = crate::interrupt::take();
    if let Some(e) = failure {
        return Err(e);
    }
    if let Some(signal) = signal {
        return Err(crate::interrupt::Interrupted(format!(
            "reproduce: {signal}: started no new step and waited for the running ones ({}; a training \
             step checkpoints first); rerun the same command to continue",
            if stopped.is_empty() {
                "none was cut".to_string()
            } else {
                format!("cut: {}", stopped.join(", "))
            }
        ))
        .into());
    }
    progress(&format!(
        "job finished in {:.1} s ({slots} processes side by side); report: {}",
        t_job.elapsed().as_secs_f64(),
        a.out.join("RESULTS.md").display()
    ));
    Ok(steps
        .iter()
        .zip(results)
        .filter_map(|(st, r)| {
            r.map(|t| Outcome { name: st.name.clone(), status: t.status, seconds: t.seconds })
        })
        .collect())
}

/// The plan as shell lines (`lcdrive reproduce --dry-run`).
pub fn describe(cfg: &Config, a: &JobArgs) -> Result<String> {
    let mut out = String::new();
    for st in plan(cfg, a)? {
        let done = if st.done.is_done()? { "  # done" } else { "" };
        let opt = if st.optional { "  # optional" } else { "" };
        for c in &st.commands {
            out.push_str(&format!("lcdrive {}{done}{opt}\n", c.join(" ")));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn step(name: &str, needs: &[&str]) -> Step {
        Step {
            name: name.into(),
            group: "g".into(),
            commands: vec![],
            done: Done::Files(vec![]),
            optional: false,
            needs: needs.iter().map(|x| x.to_string()).collect(),
            refresh: false,
            estimate_s: 1.0,
        }
    }

    /// A short independent step listed first waits behind the start of the long chain: with two
    /// slots, plan order would run `quick` beside `a` and leave one core idle while `b` and
    /// `c` run alone.
    #[test]
    fn ready_steps_go_by_longest_remaining_chain() {
        let steps = [
            step("root", &[]),
            step("quick", &["root"]),
            step("a", &["root"]),
            step("b", &["a"]),
            step("c", &["b"]),
        ];
        let secs = [1.0, 5.0, 2.0, 3.0, 4.0];
        let chain = critical_path(&steps, &secs);
        assert_eq!(chain, [10.0, 5.0, 9.0, 7.0, 4.0]);
        assert_eq!(by_critical_path(&chain), [0, 2, 3, 1, 4]);
        // Equal chains keep plan order.
        assert_eq!(by_critical_path(&[1.0, 1.0, 2.0]), [2, 0, 1]);
    }

    /// The demo plan: every training chain is ordered before the evaluations it feeds, and the
    /// estimates follow the configured step counts.
    #[test]
    fn the_demo_plan_starts_with_its_longest_chain() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let path = root.join("configs/demo.toml");
        let cfg = Config::load(Some(&path), &[]).unwrap();
        let out = Path::new("/nonexistent/demo");
        let steps = plan(&cfg, &JobArgs { config_path: &path, sets: &[], out }).unwrap();
        let secs: Vec<f64> = steps.iter().map(|s| s.estimate_s).collect();
        let chain = critical_path(&steps, &secs);
        let at = |n: &str| steps.iter().position(|s| s.name == n).unwrap();
        let s1 = at("seed0/s1-latent");
        assert_eq!(secs[s1], cfg.train.stage1.steps as f64 * EST_STEP_S[1]);
        // Stage 1 → Stage 2 → its evaluation is longer than evaluating the Stage-0 model.
        assert!(chain[at("seed0/s0-lwm0")] > chain[at("seed0/s0-none")], "{chain:?}");
        let order = by_critical_path(&chain);
        let pos = |i: usize| order.iter().position(|&o| o == i).unwrap();
        assert!(pos(s1) < pos(at("eval/seed0/none")));
        assert!(pos(at("synth")) == 0);
    }

    /// Every seed's Latent CoT* is evaluated again under each usage ablation (untimed, on the
    /// evaluation split, after its Stage-1 run), unless `reproduce.usage_ablations = false`.
    #[test]
    fn usage_ablations_evaluate_every_seeds_latent_star() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let path = root.join("configs/demo.toml");
        let out = Path::new("/nonexistent/demo");
        for on in [true, false] {
            let sets = [format!("reproduce.usage_ablations={on}")];
            let cfg = Config::load(Some(&path), &sets).unwrap();
            let steps = plan(&cfg, &JobArgs { config_path: &path, sets: &sets, out }).unwrap();
            let ablated: Vec<&Step> = steps.iter().filter(|s| s.name.contains("-ablate-")).collect();
            assert_eq!(ablated.len(), if on { 4 * cfg.reproduce.seeds } else { 0 });
            for seed in 0..cfg.reproduce.seeds * on as usize {
                for a in Ablation::ALL {
                    let st = ablated
                        .iter()
                        .find(|s| s.name == format!("eval/seed{seed}/latent-gt-ablate-{}", a.name()))
                        .unwrap();
                    assert_eq!(st.needs, vec![format!("seed{seed}/s1-latent")]);
                    for c in &st.commands {
                        let c = c.join(" ");
                        assert!(c.contains(&format!("--ablate {}", a.name())), "{c}");
                        assert!(
                            c.contains("--lwm gt") && c.contains("--latency 0") && c.contains("--split test"),
                            "{c}"
                        );
                        assert!(c.contains(&format!("/nonexistent/demo/seed{seed}/s1-latent ")), "{c}");
                    }
                }
            }
        }
    }

    /// `seed_scope = "all"`: every seed after the master has its own benchmark, codebook and LWM
    /// encoder, which its runs use; `"training"` shares the master's. The final rows are
    /// evaluated on the test split, and the first seed's headline rows also drive closed loop.
    #[test]
    fn a_seed_replicates_the_benchmark_unless_told_otherwise() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let path = root.join("configs/demo.toml");
        let out = Path::new("/nonexistent/demo");
        let args = |c: &Step| c.commands.iter().flatten().cloned().collect::<Vec<String>>().join(" ");
        for (scope, own) in [("all", true), ("training", false)] {
            let sets = [format!("reproduce.seed_scope=\"{scope}\"")];
            let cfg = Config::load(Some(&path), &sets).unwrap();
            let steps = plan(&cfg, &JobArgs { config_path: &path, sets: &sets, out }).unwrap();
            let find = |n: &str| steps.iter().find(|s| s.name == n);
            for n in ["seed1/synth", "seed1/codebook", "seed1/lwm", "seed1/vit"] {
                assert_eq!(find(n).is_some(), own, "{scope}: {n}");
            }
            let none1 = find("seed1/s0-none").unwrap();
            assert_eq!(
                args(none1).contains("/nonexistent/demo/seed1/data "),
                own,
                "{scope}: {}",
                args(none1)
            );
            assert_eq!(none1.needs.contains(&"seed1/lwm".to_string()), own);
            assert_eq!(none1.needs.contains(&"seed1/vit".to_string()), own);
            let vit = if own { "/nonexistent/demo/seed1/vit" } else { "/nonexistent/demo/vit" };
            assert!(args(none1).contains(&format!("--vit-dir {vit}")), "{}", args(none1));
            // The matched baselines continue their Stage-0 run under Stage 1's schedule.
            let m = find("seed1/s0-none-matched").unwrap();
            assert_eq!(m.needs, vec!["seed1/s0-none".to_string()]);
            let a = args(m);
            assert!(a.contains("--init /nonexistent/demo/seed1/s0-none") && !a.contains("--vit-dir"), "{a}");
            let st1 = &cfg.train.stage1;
            for want in [format!("train.stage0.steps={}", st1.steps), format!("train.stage0.lr={:e}", st1.lr)]
            {
                assert!(a.contains(&want), "{want}: {a}");
            }
            let t = find("seed1/s0-text-matched").unwrap();
            assert!(args(t).contains("--init /nonexistent/demo/seed1/s0-text"), "{}", args(t));
            let none0 = find("seed0/s0-none").unwrap();
            assert!(args(none0).contains("/nonexistent/demo/data "), "{}", args(none0));
            let eval1 = find("eval/seed1/none").unwrap();
            assert!(args(eval1).contains("--split test"), "{}", args(eval1));
            assert!(find("sim/seed0/lcdrive-pred").is_some() && find("sim/seed1/none").is_none());
            let mlp = find("sim/seed0/privileged-ego").unwrap();
            assert!(mlp.needs.contains(&"seed0/privileged-ego".to_string()), "{:?}", mlp.needs);
            assert!(find("eval/seed1/lwm0-gt").is_some());
            // Every Table-1 row in every seed (the demo has three) but the unmatched Text CoT,
            // which the claims do not read; the App.-C sweep on the first.
            for row in [
                "lwm0-gt",
                "lwm0-rl-gt",
                "lwm0-matched-gt",
                "latent-gt",
                "latent-rl-gt",
                "text-matched",
                "text-observable",
                "none-matched",
            ] {
                assert!(find(&format!("eval/seed2/{row}")).is_some(), "{scope}: {row}");
            }
            assert!(find("eval/seed0/text").is_some() && find("eval/seed2/text").is_none(), "{scope}");
            assert_eq!(find("seed2/text-tokenizer").is_some(), own, "{scope}");
            assert_eq!(find("seed2/text-tokenizer-observable").is_some(), own, "{scope}");
            let obs = find("seed2/s0-text-observable").unwrap();
            assert!(args(obs).contains("--set text.rationale=observable"), "{}", args(obs));
            assert!(find("seed0/s1-latent-k1b2").is_some() && find("seed1/s1-latent-k1b2").is_none());
        }
    }

    /// `tokens_matched_baseline`: None trains once more on the first seed, for as many steps as
    /// give it Latent CoT's decoder tokens (its Stage-0 part LWM0-only*'s shorter sequences).
    #[test]
    fn the_tokens_matched_baseline_trains_none_longer_on_the_first_seed() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let path = root.join("configs/demo.toml");
        let out = Path::new("/nonexistent/demo");
        let sets = ["reproduce.tokens_matched_baseline=true".to_string()];
        let cfg = Config::load(Some(&path), &sets).unwrap();
        let n = tokens_matched_steps(&cfg);
        let matched = cfg.train.stage0.steps + cfg.train.stage1.steps;
        let ratio = n as f64 / matched as f64;
        // Between 1 (every sequence as short as None's) and the latent/None length ratio.
        let spec = crate::run::spec(&cfg, cfg.codebook.k, 4, (cfg.camera.height, cfg.camera.width));
        let len = |v: Variant| spec.layout_spec(v, 0).build(&spec.vocab()).len() as f64;
        let top = len(Variant::Latent) / len(Variant::None);
        assert!(ratio > 1.05 && ratio < top, "{n} steps, {ratio}× the matched {matched} (latent/none {top})");
        let steps = plan(&cfg, &JobArgs { config_path: &path, sets: &sets, out }).unwrap();
        let find = |n: &str| steps.iter().find(|s| s.name == n);
        let run = find("seed0/s0-none-tokens").unwrap();
        let args = run.commands.iter().flatten().cloned().collect::<Vec<String>>().join(" ");
        assert!(args.contains(&format!("--set train.stage0.steps={n}")), "{args}");
        assert!(find("eval/seed0/none-tokens").is_some() && find("seed1/s0-none-tokens").is_none());
        let cfg = Config::load(Some(&path), &[]).unwrap();
        let steps = plan(&cfg, &JobArgs { config_path: &path, sets: &[], out }).unwrap();
        assert!(steps.iter().all(|s| !s.name.contains("none-tokens")));
    }
}
