//! Command-line definitions and dispatch. Raw arguments become typed values here (clap value
//! enums, parsed specs), every check that involves several flags is in [`eval_planner`] and the
//! train arms, and each arm loads the typed config and calls one library function.
use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use clap::{Args, Parser, Subcommand};

use crate::config::{Config, DeviceSpec, LwmSource};
use crate::data::Split;
use crate::eval::closed_loop::SimPlanner;
use crate::eval::evaluate::{EvalPlanner, ShardSpec};
use crate::eval::model::Ablation;
use crate::eval::planner::PlannerKind;
use crate::lock::DirLock;
use crate::model::privileged::PrivilegedInputs;
use crate::model::sequence::Variant;

#[derive(Debug, Parser)]
#[command(
    name = "lcdrive",
    version,
    about = "LCDrive: latent chain-of-thought world modeling for end-to-end driving"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// `--config FILE`, repeated `--set a.b=value`, and `--seed N` (a shorthand for `--set seed=N`).
#[derive(Debug, Args, Clone, Default)]
pub struct ConfigArgs {
    /// TOML config file (configs/tiny.toml, configs/demo.toml, configs/paper.toml).
    #[arg(long, short = 'c')]
    pub config: Option<PathBuf>,
    /// Override one config key, e.g. `--set data.train_clips=128`. Repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Master seed (overrides `seed` in the config).
    #[arg(long)]
    pub seed: Option<u64>,
}

impl ConfigArgs {
    pub fn load(&self) -> Result<Config> {
        let mut sets = self.sets.clone();
        if let Some(s) = self.seed {
            sets.push(format!("seed={s}"));
        }
        Config::load(self.config.as_deref(), &sets)
    }
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Datasets: synthesize the embedded benchmark, inspect and validate shards.
    #[command(subcommand)]
    Data(DataCommand),
    /// Pictures: camera views and BEV plots of clips.
    #[command(subcommand)]
    Viz(VizCommand),
    /// The trajectory codebook (k-means over Δ-poses).
    #[command(subcommand)]
    Codebook(CodebookCommand),
    /// Train a stage: `lwm` (encoder pretraining), `0`, `1` or `2` (GRPO).
    Train(TrainArgs),
    /// Evaluate a planner on a split (ADE, OffRoad, Coll, Corner Dist); writes OUT/eval.json.
    Eval {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Dataset directory.
        #[arg(long)]
        data: PathBuf,
        #[arg(long, value_enum, default_value_t = Split::Val)]
        split: Split,
        /// A reference planner, `model` (a trained run: `--run`) or `file` (trajectories another
        /// program wrote: `--predictions`).
        #[arg(long, value_enum)]
        planner: PlannerKind,
        /// Codebook file (for codebook-gt; a model run names its own).
        #[arg(long)]
        codebook: Option<PathBuf>,
        /// Run directory of a trained model (`lcdrive train` output), for `--planner model`.
        #[arg(long)]
        run: Option<PathBuf>,
        /// Predictions file for `--planner file`: safetensors with `trajectories` [clips, samples,
        /// 64, 3] in rig(t0), optional `proposals`, and metadata `clip_ids` (README, "Scoring
        /// predictions made elsewhere").
        #[arg(long)]
        predictions: Option<PathBuf>,
        /// LWM tokens during generation: `pred` (f_phi, the deployable model) or `gt` (oracle
        /// rows, *: encoded from GT boxes along the model's own proposals).
        #[arg(long, value_enum, default_value_t = LwmSource::Pred)]
        lwm: LwmSource,
        /// Evaluate only clips INDEX, INDEX + COUNT, … of the split (`lcdrive report` merges shards).
        #[arg(long, value_name = "INDEX/COUNT")]
        shard: Option<ShardSpec>,
        /// Model planners: time this many clips at batch 1, one sample, after the evaluation.
        #[arg(long, default_value_t = 20)]
        latency: usize,
        /// Output directory (eval.json).
        #[arg(long)]
        out: PathBuf,
        /// Also write clips, predictions and per-sample metrics as JSON (for scripts/metrics_ref.py;
        /// `lcdrive predictions from-export` turns it into a `--planner file` predictions file).
        #[arg(long)]
        export: Option<PathBuf>,
        /// Evaluate only the first N clips of the split.
        #[arg(long)]
        limit: Option<usize>,
        /// A usage ablation of a latent run (`--planner model`): what the final action reads
        /// instead of its own reasoning (docs/reasoning.md).
        #[arg(long, value_enum)]
        ablate: Option<Ablation>,
    },
    /// Closed-loop evaluation in the synthetic world: the planner drives from each val clip's
    /// rebuilt t0 state, replanning on what it sees, the agents react; NAVSIM-style scores.
    /// Writes OUT/closed_loop.json.
    Sim {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Dataset directory (written by `lcdrive data synth`).
        #[arg(long)]
        data: PathBuf,
        #[arg(long, value_enum, default_value_t = Split::Val)]
        split: Split,
        /// `expert` (the world's reactive expert), `gt-replay` (its poses, replayed),
        /// `constant-velocity`, or `model` (a trained run, or a privileged planner's: `--run`).
        #[arg(long, value_enum)]
        planner: SimPlanner,
        /// Run directory of a trained model, for `--planner model`.
        #[arg(long)]
        run: Option<PathBuf>,
        /// LWM tokens during generation: `pred` (f_phi) or `gt` (LWM_0 from the observed past;
        /// closed loop has no future to encode later states from).
        #[arg(long, value_enum, default_value_t = LwmSource::Pred)]
        lwm: LwmSource,
        /// Drive only clips INDEX, INDEX + COUNT, … of the split.
        #[arg(long, value_name = "INDEX/COUNT")]
        shard: Option<ShardSpec>,
        /// Drive only the first N clips of the split.
        #[arg(long)]
        limit: Option<usize>,
        /// Output directory (closed_loop.json).
        #[arg(long)]
        out: PathBuf,
    },
    /// Predictions files (`eval --planner file`): convert an `eval --export` file into one.
    #[command(subcommand)]
    Predictions(PredictionsCommand),
    /// The Text-CoT baseline's text tokenizer.
    #[command(subcommand, name = "text-tokenizer")]
    TextTokenizer(TextTokenizerCommand),
    /// Merge eval.json files (shards included) into RESULTS.md: Tables 1–2, reasoning analysis,
    /// inference cost, efficiency curve (PNG), claims check, config and seed of every row.
    Report {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// eval.json files, or directories searched for them.
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
        /// The Markdown file to write.
        #[arg(long, default_value = "RESULTS.md")]
        out: PathBuf,
        /// Directory for the figures (linked relative to `--out`).
        #[arg(long, default_value = "results")]
        figures: PathBuf,
        /// `timings.json` of `lcdrive reproduce` (wall time per step).
        #[arg(long)]
        timings: Option<PathBuf>,
        /// Replace an existing `--out` outside a directory lcdrive writes (such as a committed
        /// RESULTS.md); in a `reproduce` job directory it is replaced without asking.
        #[arg(long)]
        force: bool,
    },
    /// The main job: synthesize → codebook → LWM → Stage 0/1/2 of every row → eval → report.
    /// Resumable: rerunning skips every step whose final artefact exists.
    Reproduce {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Directory for everything the job writes (data, runs, evals, logs, RESULTS.md).
        #[arg(long)]
        out: PathBuf,
        /// Print the plan (one `lcdrive` command line per step) instead of running it.
        #[arg(long)]
        dry_run: bool,
    },
    /// Inspect or run HF-format weights (Qwen3 decoder, DINOv2 ViT); build the `[model]` backbone.
    #[command(subcommand)]
    Weights(WeightsCommand),
    /// Configs: print one resolved, with every key's meaning.
    #[command(subcommand)]
    Config(ConfigCommand),
}

#[derive(Debug, Subcommand)]
pub enum ConfigCommand {
    /// Print the resolved config (`--config`, the files it `extends`, `--set`) as TOML: every
    /// key with its value, defaults included, under its doc comment. The output loads as a
    /// config that resolves to the same values.
    Show {
        #[command(flatten)]
        cfg: ConfigArgs,
    },
}

/// What `lcdrive train` trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Stage {
    /// LWM agent-encoder pretraining by trajectory forecasting.
    Lwm,
    /// ViT pretraining on the frames' BEV grid (drivable area, vehicles, VRUs).
    Vit,
    /// Stage 0: non-reasoning SFT.
    #[value(name = "0")]
    S0,
    /// Stage 1: latent-CoT cold start.
    #[value(name = "1")]
    S1,
    /// Stage 2: GRPO.
    #[value(name = "2")]
    S2,
    /// A privileged reference planner: no camera, ground-truth inputs (`--inputs`).
    Privileged,
}

#[derive(Debug, Args)]
pub struct TrainArgs {
    #[arg(long, value_enum)]
    pub stage: Stage,
    /// Model variant where a stage has several (stage 0: none (default), lwm0, text; stage 1:
    /// latent; stage 2: that of `--init`).
    #[arg(long, value_enum)]
    pub variant: Option<Variant>,
    #[command(flatten)]
    pub cfg: ConfigArgs,
    /// Dataset directory (holds manifest.json).
    #[arg(long)]
    pub data: PathBuf,
    /// Run directory for checkpoints, weights and reports.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue from the newest checkpoint in `--out`.
    #[arg(long)]
    pub resume: bool,
    /// Codebook (`lcdrive codebook fit` output) the model's action tokens index (stages 0–2).
    #[arg(long)]
    pub codebook: Option<PathBuf>,
    /// Pretrained LWM directory (`train --stage lwm` output) to start the encoder from.
    #[arg(long)]
    pub lwm_dir: Option<PathBuf>,
    /// Pretrained ViT directory (`train --stage vit` output) to start the image encoder from
    /// (stage 0; later stages inherit it through `--init`). Required with `vit.trainable = false`.
    #[arg(long)]
    pub vit_dir: Option<PathBuf>,
    /// Run directory whose newest checkpoint initialises the model (stage 1: the Stage-0 run).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Frozen Stage-0 run that samples the Stage-1 proposal bank (default: `--init`).
    #[arg(long)]
    pub teacher: Option<PathBuf>,
    /// `--stage privileged`: the ground truth it reads, `ego` (history) or `ego-agents` (and
    /// the other road users' history).
    #[arg(long, value_enum)]
    pub inputs: Option<PrivilegedInputs>,
}

impl TrainArgs {
    fn sft(&self, stage: u8, default_variant: Variant) -> Result<()> {
        let cfg = self.cfg.load()?;
        let codebook =
            self.codebook.as_deref().ok_or_else(|| anyhow::anyhow!("--codebook FILE is required"))?;
        let _lock = DirLock::acquire(&self.out)?;
        let summary = crate::train::stages::run_sft(
            &cfg,
            &crate::train::stages::SftArgs {
                stage,
                variant: self.variant.unwrap_or(default_variant),
                data: &self.data,
                out: &self.out,
                codebook,
                lwm_dir: self.lwm_dir.as_deref(),
                vit_dir: self.vit_dir.as_deref(),
                init: self.init.as_deref(),
                teacher: self.teacher.as_deref(),
                resume: self.resume,
            },
        )?;
        print!("{summary}");
        Ok(())
    }
}

#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// Generate the synthetic benchmark (train and val splits) into OUT.
    Synth {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Output dataset directory.
        #[arg(long)]
        out: PathBuf,
    },
    /// Print counts per split and scenario, and validate every shard and clip (against
    /// `[data.limits]` of the config, or its defaults).
    Inspect {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Dataset directory (holds manifest.json).
        dir: PathBuf,
    },
}

#[derive(Debug, Subcommand)]
pub enum PredictionsCommand {
    /// Turn an `lcdrive eval --export` file (any planner) into a predictions file: its samples
    /// (and proposals) as F64 `trajectories`, so `eval --planner file` reproduces its numbers.
    FromExport {
        /// The export (`lcdrive eval --export FILE`).
        export: PathBuf,
        /// The predictions file to write (.safetensors).
        #[arg(long)]
        out: PathBuf,
        /// The row's name (default: the exported planner's); the row is labelled `file:NAME`.
        #[arg(long)]
        name: Option<String>,
    },
}

#[derive(Debug, Subcommand)]
pub enum TextTokenizerCommand {
    /// Fit a byte-level BPE (`text.vocab_size`, `text.min_frequency`) on the train split's
    /// rationales; prints the token statistics of both splits.
    Fit {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Dataset directory.
        #[arg(long)]
        data: PathBuf,
        /// Output tokenizer.json (set it as `text.tokenizer`).
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Debug, Subcommand)]
pub enum WeightsCommand {
    /// Print an HF directory's config and parameter count; with `--inputs` and `--out`, run it
    /// (Qwen3: `input_ids` → `last_hidden_state`, `logits`; DINOv2: `pixel_values` →
    /// `last_hidden_state`) and write the outputs.
    Inspect {
        /// HF-format directory (config.json + model.safetensors).
        dir: PathBuf,
        /// safetensors file with `input_ids` or `pixel_values`.
        #[arg(long, requires = "out")]
        inputs: Option<PathBuf>,
        /// safetensors file to write the outputs to.
        #[arg(long, requires = "inputs")]
        out: Option<PathBuf>,
        /// cpu, cuda:N or auto.
        #[arg(long, default_value = "cpu")]
        device: DeviceSpec,
    },
    /// Build the config's `[model]` backbone: parameter counts, optionally one forward
    /// (`--forward`) and HF directories of the initial weights (`--out DIR`).
    Init {
        #[command(flatten)]
        cfg: ConfigArgs,
        #[arg(long)]
        forward: bool,
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
pub enum CodebookCommand {
    /// k-means on the train split's Δ-poses; prints the reconstruction floor on val.
    Fit {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Dataset directory.
        #[arg(long)]
        data: PathBuf,
        /// Output codebook (.safetensors).
        #[arg(long)]
        out: PathBuf,
        /// Also write the scaled Δ-poses that were clustered as .npy (for scripts/kmeans_ref.py).
        #[arg(long)]
        export_points: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
pub enum VizCommand {
    /// Both camera views and a BEV plot of one clip, as PNG.
    Clip {
        /// Dataset directory.
        dir: PathBuf,
        /// Clip id.
        #[arg(long)]
        id: String,
        /// Split to look in.
        #[arg(long, value_enum, default_value_t = Split::Val)]
        split: Split,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
        /// Show every camera frame (default: only the t0 frame).
        #[arg(long)]
        all_frames: bool,
    },
    /// Fig. 4 for an evaluated row: camera frames + BEV with GT, agents, proposal branches and
    /// final trajectories, for a few clips per scenario.
    Run {
        /// An eval.json of a model row, or a directory of its shard files.
        eval: PathBuf,
        /// Dataset directory the row was evaluated on.
        #[arg(long)]
        data: PathBuf,
        #[arg(long, value_enum, default_value_t = Split::Val)]
        split: Split,
        /// Output directory (PNGs and index.md).
        #[arg(long)]
        out: PathBuf,
        /// Clips per scenario category.
        #[arg(long, default_value_t = 2)]
        per_scenario: usize,
    },
    /// A closed-loop rollout (`lcdrive sim`) as a BEV strip per clip: where the ego drove, the
    /// plan it followed at each instant and the road users' reactions, for a few clips per
    /// scenario.
    Sim {
        /// A closed_loop.json, or a directory of them (shards of one run).
        sim: PathBuf,
        /// Dataset directory the run drove (default: the one closed_loop.json names).
        #[arg(long)]
        data: Option<PathBuf>,
        /// Output directory (PNGs and index.md).
        #[arg(long)]
        out: PathBuf,
        /// Clips per scenario category.
        #[arg(long, default_value_t = 2)]
        per_scenario: usize,
        /// Instants per strip, spread evenly from t0 to the end of the run.
        #[arg(long, default_value_t = 5)]
        panels: usize,
    },
}

/// Print a warning for every `--set` key `command` does not read (`model`: the run it loads, or
/// why none is loaded); refuse one that contradicts the run's model.
fn warn_unread(
    command: crate::eval::overrides::Command,
    sets: &[String],
    cfg: &Config,
    model: std::result::Result<&Path, String>,
) -> Result<()> {
    for w in crate::eval::overrides::check(command, sets, cfg, model)? {
        eprintln!("warning: {w}");
    }
    Ok(())
}

/// `--planner`, `--run`, `--predictions`, `--lwm` and `--codebook` of `lcdrive eval` as one typed
/// choice.
fn eval_planner<'a>(
    planner: PlannerKind,
    run: Option<&'a Path>,
    predictions: Option<&'a Path>,
    lwm: LwmSource,
    codebook: Option<&Path>,
) -> Result<EvalPlanner<'a>> {
    if predictions.is_some() && planner != PlannerKind::File {
        bail!("--predictions is for --planner file (got --planner {})", planner.name());
    }
    match (planner, run) {
        (PlannerKind::Model, Some(run)) => Ok(EvalPlanner::Model { run, lwm }),
        (PlannerKind::Model, None) => bail!("--planner model needs --run RUN_DIR (a `lcdrive train` output)"),
        (p, Some(_)) => bail!("--run is for --planner model (got --planner {})", p.name()),
        (PlannerKind::File, None) => match predictions {
            Some(predictions) => Ok(EvalPlanner::File { predictions }),
            None => bail!("--planner file needs --predictions FILE (safetensors: `trajectories` and metadata `clip_ids`)"),
        },
        (PlannerKind::CodebookGt, None) if codebook.is_none() => {
            bail!("planner `codebook-gt` needs --codebook FILE (from `lcdrive codebook fit`)")
        }
        (p, None) => Ok(EvalPlanner::Reference(p)),
    }
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Data(DataCommand::Synth { cfg, out }) => {
            let cfg = cfg.load()?;
            let _lock = DirLock::acquire(&out)?;
            let t = std::time::Instant::now();
            let m = crate::world::synth::synth(&cfg, &out)?;
            let n: usize = m.splits.values().map(|s| s.clips).sum();
            println!("wrote {n} clips to {} in {:.1} s", out.display(), t.elapsed().as_secs_f64());
            Ok(())
        }
        Command::Data(DataCommand::Inspect { cfg, dir }) => {
            let cfg = cfg.load()?;
            let report =
                crate::data::inspect::inspect(&dir, &cfg.data.limits, cfg.eval.interactive_threshold_m)?;
            print!("{report}");
            Ok(())
        }
        Command::Viz(VizCommand::Clip { dir, id, split, out, all_frames }) => {
            crate::viz::viz_clip(&dir, split, &id, &out, all_frames)
        }
        Command::Viz(VizCommand::Run { eval, data, split, out, per_scenario }) => {
            print!("{}", crate::viz::viz_run(&eval, &data, split, &out, per_scenario)?);
            Ok(())
        }
        Command::Viz(VizCommand::Sim { sim, data, out, per_scenario, panels }) => {
            print!("{}", crate::viz::viz_sim(&sim, data.as_deref(), &out, per_scenario, panels)?);
            Ok(())
        }
        Command::Codebook(CodebookCommand::Fit { cfg, data, out, export_points }) => {
            let cfg = cfg.load()?;
            print!("{}", crate::codebook::run_fit(&cfg, &data, &out, export_points.as_deref())?);
            Ok(())
        }
        Command::Train(a) if a.stage == Stage::Privileged => {
            let inputs = a.inputs.ok_or_else(|| {
                anyhow::anyhow!(
                    "--stage privileged needs --inputs ego|ego-agents (what ground truth it reads)"
                )
            })?;
            if a.variant.is_some()
                || a.codebook.is_some()
                || a.lwm_dir.is_some()
                || a.vit_dir.is_some()
                || a.init.is_some()
                || a.teacher.is_some()
            {
                bail!("--stage privileged takes only --inputs, --data, --out and --resume (no --variant, --codebook, --lwm-dir, --vit-dir, --init, --teacher)");
            }
            let cfg = a.cfg.load()?;
            let _lock = DirLock::acquire(&a.out)?;
            let args = crate::train::privileged::PrivilegedArgs {
                inputs,
                data: &a.data,
                out: &a.out,
                resume: a.resume,
            };
            print!("{}", crate::train::privileged::run_privileged(&cfg, &args)?);
            Ok(())
        }
        Command::Train(a) if a.inputs.is_some() => {
            bail!("--inputs is for --stage privileged")
        }
        Command::Train(a) => match a.stage {
            Stage::Privileged => unreachable!("dispatched above"),
            Stage::Lwm => {
                if let Some(v) = a.variant {
                    bail!("`train --stage lwm` has no variants (got `--variant {}`)", v.name());
                }
                let cfg = a.cfg.load()?;
                let _lock = DirLock::acquire(&a.out)?;
                let report = crate::train::lwm::run(&cfg, &a.data, &a.out, a.resume)?;
                print!("{}", report.summary());
                Ok(())
            }
            Stage::Vit => {
                if a.variant.is_some()
                    || a.codebook.is_some()
                    || a.lwm_dir.is_some()
                    || a.vit_dir.is_some()
                    || a.init.is_some()
                    || a.teacher.is_some()
                {
                    bail!("`train --stage vit` takes only --data, --out and --resume");
                }
                let cfg = a.cfg.load()?;
                let _lock = DirLock::acquire(&a.out)?;
                let report = crate::train::vit::run(&cfg, &a.data, &a.out, a.resume)?;
                print!("{}", report.summary());
                Ok(())
            }
            Stage::S0 => a.sft(0, Variant::None),
            Stage::S1 => a.sft(1, Variant::Latent),
            Stage::S2 => {
                let cfg = a.cfg.load()?;
                let init = a.init.as_deref().ok_or_else(|| {
                    anyhow::anyhow!("stage 2 starts from a trained run: pass --init RUN_DIR (Stage 0 or 1)")
                })?;
                if a.lwm_dir.is_some() || a.teacher.is_some() || a.vit_dir.is_some() {
                    bail!("stage 2 takes its LWM, ViT and model from --init (no --lwm-dir / --vit-dir / --teacher)");
                }
                let _lock = DirLock::acquire(&a.out)?;
                let summary = crate::train::stages::run_grpo(
                    &cfg,
                    &crate::train::stages::GrpoArgs {
                        init,
                        variant: a.variant,
                        data: &a.data,
                        out: &a.out,
                        codebook: a.codebook.as_deref(),
                        resume: a.resume,
                    },
                )?;
                print!("{summary}");
                Ok(())
            }
        },
        Command::Eval {
            cfg,
            data,
            split,
            planner,
            codebook,
            run,
            predictions,
            lwm,
            shard,
            latency,
            out,
            export,
            limit,
            ablate,
        } => {
            if ablate.is_some() && planner != PlannerKind::Model {
                bail!("--ablate is for --planner model (got --planner {})", planner.name());
            }
            let sets = cfg.sets.clone();
            let cfg = cfg.load()?;
            let args = crate::eval::evaluate::EvalArgs {
                data: &data,
                split,
                planner: eval_planner(
                    planner,
                    run.as_deref(),
                    predictions.as_deref(),
                    lwm,
                    codebook.as_deref(),
                )?,
                codebook: codebook.as_deref(),
                shard,
                latency,
                out: &out,
                export: export.as_deref(),
                limit,
                ablate,
            };
            let model = match args.planner {
                EvalPlanner::Model { run, .. } => Ok(run),
                EvalPlanner::Reference(p) => Err(format!("--planner {}", p.name())),
                EvalPlanner::File { .. } => Err("--planner file".to_string()),
            };
            warn_unread(crate::eval::overrides::Command::Eval, &sets, &cfg, model)?;
            let _lock = DirLock::acquire(&out)?;
            print!("{}", crate::eval::evaluate::run(&cfg, &args)?);
            Ok(())
        }
        Command::Predictions(PredictionsCommand::FromExport { export, out, name }) => {
            print!("{}", crate::eval::predictions::run_from_export(&export, &out, name.as_deref())?);
            Ok(())
        }
        Command::TextTokenizer(TextTokenizerCommand::Fit { cfg, data, out }) => {
            let cfg = cfg.load()?;
            print!("{}", crate::text::tokenizer::run_fit(&cfg, &data, &out)?);
            Ok(())
        }
        Command::Report { cfg, inputs, out, figures, timings, force } => {
            let dir = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
            if out.exists() && !force && !crate::lock::is_run_dir(dir) {
                bail!(
                    "{} exists and {} is not a directory lcdrive writes (no {}): pass --force to \
                     replace it, or choose another --out",
                    out.display(),
                    dir.display(),
                    crate::lock::LOCK_FILE
                );
            }
            let name =
                cfg.config.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| "<defaults>".into());
            let config = cfg.load()?;
            print!(
                "{}",
                crate::report::run(&crate::report::ReportArgs {
                    inputs: &inputs,
                    out: &out,
                    figures: &figures,
                    config: &config,
                    config_name: &name,
                    timings: timings.as_deref(),
                })?
            );
            Ok(())
        }
        Command::Sim { cfg, data, split, planner, run, lwm, shard, limit, out } => {
            let sets = cfg.sets.clone();
            let cfg = cfg.load()?;
            let model = run.as_deref().ok_or_else(|| format!("--planner {}", planner.name()));
            warn_unread(crate::eval::overrides::Command::Sim, &sets, &cfg, model)?;
            let _lock = DirLock::acquire(&out)?;
            let args = crate::eval::closed_loop::SimArgs {
                data: &data,
                split,
                planner,
                run: run.as_deref().map(|r| (r, lwm)),
                shard,
                limit,
                out: &out,
            };
            print!("{}", crate::eval::closed_loop::run(&cfg, &args)?);
            Ok(())
        }
        Command::Reproduce { cfg, out, dry_run } => {
            let config = cfg.load()?;
            let path = cfg.config.clone().ok_or_else(|| anyhow::anyhow!("reproduce needs --config FILE"))?;
            let mut sets = cfg.sets.clone();
            if let Some(s) = cfg.seed {
                sets.push(format!("seed={s}"));
            }
            let job = crate::reproduce::JobArgs { config_path: &path, sets: &sets, out: &out };
            if dry_run {
                print!("{}", crate::reproduce::describe(&config, &job)?);
                return Ok(());
            }
            let _lock = DirLock::acquire(&out)?;
            let exe = std::env::current_exe()?;
            crate::reproduce::run(&exe, &config, &job, &mut |l| println!("{l}"))?;
            Ok(())
        }
        Command::Weights(WeightsCommand::Inspect { dir, inputs, out, device }) => {
            let dev = device.open()?;
            print!("{}", crate::model::hf::inspect(&dir, &dev)?);
            if let (Some(i), Some(o)) = (inputs, out) {
                for (name, shape) in crate::model::hf::run_inputs(&dir, &i, &o, &dev)? {
                    println!("wrote {name} {shape:?} to {}", o.display());
                }
            }
            Ok(())
        }
        Command::Config(ConfigCommand::Show { cfg }) => {
            let config = cfg.load()?;
            let from = cfg.config.as_ref().map_or("the defaults".to_string(), |p| p.display().to_string());
            let sets: String = cfg.sets.iter().map(|s| format!(" --set {s}")).collect();
            let seed = cfg.seed.map(|s| format!(" --seed {s}")).unwrap_or_default();
            print!("{}", crate::config::docs::show(&config, &format!("Resolved from {from}{sets}{seed}.")));
            Ok(())
        }
        Command::Weights(WeightsCommand::Init { cfg, forward, out }) => {
            let cfg = cfg.load()?;
            print!("{}", crate::model::hf::init_report(&cfg, forward, out.as_deref())?);
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn planner(kind: PlannerKind, run: Option<&str>, preds: Option<&str>) -> Result<EvalPlanner<'static>> {
        let leak = |s: Option<&str>| s.map(|s| &*Box::leak(PathBuf::from(s).into_boxed_path()));
        eval_planner(kind, leak(run), leak(preds), LwmSource::Pred, None)
    }

    #[test]
    fn eval_planner_cross_flag_checks() {
        let p = planner(PlannerKind::File, None, Some("p.safetensors")).unwrap();
        assert_eq!(p, EvalPlanner::File { predictions: Path::new("p.safetensors") });
        let e = planner(PlannerKind::File, None, None).unwrap_err().to_string();
        assert!(e.contains("--planner file needs --predictions"), "{e}");
        for k in [PlannerKind::Gt, PlannerKind::ConstantVelocity, PlannerKind::Model] {
            let e = planner(k, Some("run"), Some("p.safetensors")).unwrap_err().to_string();
            assert!(e.contains("--predictions is for --planner file"), "{e}");
        }
        let e = planner(PlannerKind::File, Some("run"), Some("p.safetensors")).unwrap_err().to_string();
        assert!(e.contains("--run is for --planner model") && e.contains("file"), "{e}");
        // The existing choices are unchanged.
        assert_eq!(planner(PlannerKind::Gt, None, None).unwrap(), EvalPlanner::Reference(PlannerKind::Gt));
        assert!(matches!(planner(PlannerKind::Model, Some("run"), None).unwrap(), EvalPlanner::Model { .. }));
        assert!(planner(PlannerKind::Model, None, None).is_err());
        assert!(planner(PlannerKind::CodebookGt, None, None).unwrap_err().to_string().contains("--codebook"));
    }
}
