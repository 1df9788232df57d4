//! Command-line definitions and dispatch. Raw arguments become typed values here (clap value
//! enums, parsed specs). One grammar: `--data DIR` is the dataset, `--out DIR` a directory the
//! command writes (`--out-file FILE` where it writes one file), `--config`/`--set`/`--seed` the
//! config, `--device` where a computing command runs, `--threads N` (global) the worker threads.
//! Required options are required by clap, and each `train` stage is a subcommand with only the
//! flags it takes; the cross-flag checks clap cannot express are `eval`'s ([`eval_planner`] and
//! `--ablate`). Each arm loads the typed config and calls one library function.
use std::num::NonZeroUsize;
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
    /// Worker threads of the compute pool (default: RAYON_NUM_THREADS, else one per core).
    #[arg(long, global = true, value_name = "N")]
    pub threads: Option<NonZeroUsize>,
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
        Config::load(self.config.as_deref(), &self.all_sets(None))
    }

    /// The `--set`s with `--seed` (and `--device`) as the keys they stand for.
    fn all_sets(&self, device: Option<DeviceSpec>) -> Vec<String> {
        let mut sets = self.sets.clone();
        sets.extend(self.seed.map(|s| format!("seed={s}")));
        sets.extend(device.map(|d| format!("model.device={d}")));
        sets
    }
}

/// The config of a command that computes, and `--device` (a shorthand for `--set model.device=D`).
#[derive(Debug, Args, Clone, Default)]
pub struct ComputeArgs {
    #[command(flatten)]
    pub cfg: ConfigArgs,
    /// Where the model runs: cpu, cuda:N or auto (overrides `model.device`).
    #[arg(long, value_name = "cpu|cuda:N|auto")]
    pub device: Option<DeviceSpec>,
}

impl ComputeArgs {
    pub fn load(&self) -> Result<Config> {
        Config::load(self.cfg.config.as_deref(), &self.cfg.all_sets(self.device))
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
    /// Train one stage: `lwm` or `vit` pretraining, `stage0`, `stage1`, `stage2` (GRPO), or a
    /// `privileged` reference planner. Each writes a run directory (`--out`).
    #[command(subcommand)]
    Train(TrainCommand),
    /// Evaluate a planner on a split (ADE, OffRoad, Coll, Corner Dist); writes OUT/eval.json.
    Eval {
        #[command(flatten)]
        cfg: ComputeArgs,
        /// Dataset directory.
        #[arg(long)]
        data: PathBuf,
        /// Split to evaluate on.
        #[arg(long, value_enum, default_value_t = Split::Val)]
        split: Split,
        /// A reference planner, `model` (a trained run: `--run`) or `file` (trajectories another
        /// program wrote: `--predictions`).
        #[arg(long, value_enum)]
        planner: PlannerKind,
        /// Codebook file (for codebook-gt; a model run names its own).
        #[arg(long, required_if_eq("planner", "codebook-gt"))]
        codebook: Option<PathBuf>,
        /// Run directory of a trained model (`lcdrive train` output), for `--planner model`.
        #[arg(long, required_if_eq("planner", "model"))]
        run: Option<PathBuf>,
        /// Predictions file for `--planner file`: safetensors with `trajectories` [clips, samples,
        /// 64, 3] in rig(t0), optional `proposals`, and metadata `clip_ids` (docs/evaluation.md,
        /// "Predictions made elsewhere").
        #[arg(long, required_if_eq("planner", "file"))]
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
        /// Also write clips, predictions and per-sample metrics to this JSON file (for
        /// scripts/metrics_ref.py; `lcdrive predictions from-export` turns it into a `--planner
        /// file` predictions file).
        #[arg(long, value_name = "FILE")]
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
        cfg: ComputeArgs,
        /// Dataset directory (written by `lcdrive data synth`).
        #[arg(long)]
        data: PathBuf,
        /// Split whose clips are driven.
        #[arg(long, value_enum, default_value_t = Split::Val)]
        split: Split,
        /// `expert` (the world's reactive expert), `gt-replay` (its poses, replayed),
        /// `constant-velocity`, or `model` (a trained run, or a privileged planner's: `--run`).
        #[arg(long, value_enum)]
        planner: SimPlanner,
        /// Run directory of a trained model, for `--planner model`.
        #[arg(long, required_if_eq("planner", "model"))]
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
    /// Merge eval.json files (shards included) into OUT/RESULTS.md: Tables 1–2, reasoning
    /// analysis, inference cost, efficiency curve (PNGs under OUT/results), claims check, config
    /// and seed of every row.
    Report {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// eval.json (and closed_loop.json) files, or directories searched for them.
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
        /// Output directory: RESULTS.md and its figures (results/).
        #[arg(long)]
        out: PathBuf,
        /// `timings.json` of `lcdrive reproduce` (wall time per step).
        #[arg(long, value_name = "FILE")]
        timings: Option<PathBuf>,
        /// Replace an existing OUT/RESULTS.md outside a directory lcdrive writes (such as the
        /// repository's committed RESULTS.md); in a `reproduce` job directory it is replaced
        /// without asking.
        #[arg(long)]
        force: bool,
    },
    /// The main job: synthesize → codebook → LWM → Stage 0/1/2 of every row → eval → report.
    /// Resumable: rerunning skips every step whose final artefact exists.
    #[command(mut_arg("config", |a| a.required(true)))]
    Reproduce {
        #[command(flatten)]
        cfg: ComputeArgs,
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

/// What every `lcdrive train` stage takes: its config, the dataset, the run directory.
#[derive(Debug, Args)]
pub struct TrainRun {
    #[command(flatten)]
    pub cfg: ComputeArgs,
    /// Dataset directory (holds manifest.json).
    #[arg(long)]
    pub data: PathBuf,
    /// Run directory for checkpoints, weights and reports.
    #[arg(long)]
    pub out: PathBuf,
    /// Continue from the newest checkpoint in `--out`.
    #[arg(long)]
    pub resume: bool,
}

/// The stages of `lcdrive train`, each with exactly the flags it takes.
#[derive(Debug, Subcommand)]
pub enum TrainCommand {
    /// LWM agent-encoder pretraining by trajectory forecasting.
    Lwm {
        #[command(flatten)]
        run: TrainRun,
    },
    /// ViT pretraining on the frames' BEV grid (drivable area, vehicles, VRUs).
    Vit {
        #[command(flatten)]
        run: TrainRun,
    },
    /// Stage 0: non-reasoning SFT of `none`, `lwm0` or `text`.
    Stage0 {
        #[command(flatten)]
        run: TrainRun,
        /// Model variant.
        #[arg(long, default_value = "none", value_parser = variants(&[Variant::None, Variant::Lwm0, Variant::Text]))]
        variant: Variant,
        /// Codebook (`lcdrive codebook fit` output) the model's action tokens index.
        #[arg(long)]
        codebook: PathBuf,
        /// Pretrained LWM directory (`train lwm` output) to start the encoder from.
        #[arg(long)]
        lwm_dir: Option<PathBuf>,
        /// Pretrained ViT directory (`train vit` output) to start the image encoder from.
        /// Required with `vit.trainable = false` unless `--init` brings the ViT.
        #[arg(long, conflicts_with = "init")]
        vit_dir: Option<PathBuf>,
        /// Run directory whose newest checkpoint initialises the model (continuing a Stage-0 run).
        #[arg(long)]
        init: Option<PathBuf>,
    },
    /// Stage 1: latent-CoT cold start of the `latent` variant from a Stage-0 run.
    Stage1 {
        #[command(flatten)]
        run: TrainRun,
        /// Codebook (`lcdrive codebook fit` output) the model's action tokens index.
        #[arg(long)]
        codebook: PathBuf,
        /// The Stage-0 run whose newest checkpoint initialises the model (its ViT included).
        #[arg(long)]
        init: PathBuf,
        /// Frozen Stage-0 run that samples the proposal bank (default: `--init`).
        #[arg(long)]
        teacher: Option<PathBuf>,
        /// Pretrained LWM directory (`train lwm` output) to start the encoder from.
        #[arg(long)]
        lwm_dir: Option<PathBuf>,
    },
    /// Stage 2: GRPO from a Stage-0 or Stage-1 run (its LWM, ViT and codebook come with it).
    Stage2 {
        #[command(flatten)]
        run: TrainRun,
        /// The run whose newest checkpoint initialises the policy.
        #[arg(long)]
        init: PathBuf,
        /// Model variant (default, and the only one accepted: that of `--init`).
        #[arg(long, value_enum)]
        variant: Option<Variant>,
        /// Codebook, checked against the one `--init` was trained with.
        #[arg(long)]
        codebook: Option<PathBuf>,
    },
    /// A privileged reference planner: no camera, ground-truth inputs.
    Privileged {
        #[command(flatten)]
        run: TrainRun,
        /// The ground truth it reads: `ego` (history) or `ego-agents` (and the other road users'
        /// history).
        #[arg(long, value_enum)]
        inputs: PrivilegedInputs,
    },
}

/// A `--variant` parser accepting only `allowed` (clap names the accepted values).
fn variants(allowed: &'static [Variant]) -> impl clap::builder::TypedValueParser<Value = Variant> {
    use clap::builder::TypedValueParser;
    use clap::ValueEnum;
    clap::builder::PossibleValuesParser::new(allowed.iter().filter_map(Variant::to_possible_value))
        .map(|s| Variant::from_str(&s, false).expect("a possible value names a variant"))
}

fn train_sft(run: &TrainRun, a: crate::train::stages::SftArgs) -> Result<()> {
    let cfg = run.cfg.load()?;
    let _lock = DirLock::acquire(&run.out)?;
    print!("{}", crate::train::stages::run_sft(&cfg, &a)?);
    Ok(())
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
        #[arg(long)]
        data: PathBuf,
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
        out_file: PathBuf,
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
        out_file: PathBuf,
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
        #[arg(long, requires = "out_file")]
        inputs: Option<PathBuf>,
        /// safetensors file to write the outputs to.
        #[arg(long, requires = "inputs")]
        out_file: Option<PathBuf>,
        /// Where the model runs: cpu, cuda:N or auto.
        #[arg(long, value_name = "cpu|cuda:N|auto", default_value = "cpu")]
        device: DeviceSpec,
    },
    /// Build the config's `[model]` backbone: parameter counts, optionally one forward
    /// (`--forward`) and HF directories of the initial weights (`--out DIR`).
    Init {
        #[command(flatten)]
        cfg: ComputeArgs,
        /// Also run one forward pass of each part and print its output statistics.
        #[arg(long)]
        forward: bool,
        /// Directory to write HF directories of the initial weights to (decoder/, vit/).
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
        out_file: PathBuf,
        /// Also write the scaled Δ-poses that were clustered to this .npy file (for
        /// scripts/kmeans_ref.py).
        #[arg(long, value_name = "FILE")]
        export_points: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
pub enum VizCommand {
    /// Both camera views and a BEV plot of one clip, as PNG.
    Clip {
        /// Dataset directory.
        #[arg(long)]
        data: PathBuf,
        /// Clip id.
        #[arg(long)]
        id: String,
        /// Split to look in.
        #[arg(long, value_enum, default_value_t = Split::Val)]
        split: Split,
        /// Output PNG.
        #[arg(long)]
        out_file: PathBuf,
        /// Show every camera frame (default: only the t0 frame).
        #[arg(long)]
        all_frames: bool,
    },
    /// Fig. 4 for an evaluated row (`lcdrive eval` output): camera frames + BEV with GT, agents,
    /// proposal branches and final trajectories, for a few clips per scenario.
    Eval {
        /// An eval.json of a model row, or a directory of its shard files.
        eval: PathBuf,
        /// Dataset directory the row was evaluated on.
        #[arg(long)]
        data: PathBuf,
        /// Split the row was evaluated on.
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

/// `--planner`, `--run`, `--predictions` and `--lwm` of `lcdrive eval` as one typed choice. Clap
/// requires `--run` with `--planner model` and `--predictions` with `--planner file`; that neither
/// comes with another planner is the check clap cannot express.
fn eval_planner<'a>(
    planner: PlannerKind,
    run: Option<&'a Path>,
    predictions: Option<&'a Path>,
    lwm: LwmSource,
) -> Result<EvalPlanner<'a>> {
    if predictions.is_some() && planner != PlannerKind::File {
        bail!("--predictions is for --planner file (got --planner {})", planner.name());
    }
    if run.is_some() && planner != PlannerKind::Model {
        bail!("--run is for --planner model (got --planner {})", planner.name());
    }
    Ok(match planner {
        PlannerKind::Model => EvalPlanner::Model { run: run.expect("clap requires --run"), lwm },
        PlannerKind::File => {
            EvalPlanner::File { predictions: predictions.expect("clap requires --predictions") }
        }
        p => EvalPlanner::Reference(p),
    })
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
        Command::Data(DataCommand::Inspect { cfg, data }) => {
            let cfg = cfg.load()?;
            let report =
                crate::data::inspect::inspect(&data, &cfg.data.limits, cfg.eval.interactive_threshold_m)?;
            print!("{report}");
            Ok(())
        }
        Command::Viz(VizCommand::Clip { data, id, split, out_file, all_frames }) => {
            crate::viz::viz_clip(&data, split, &id, &out_file, all_frames)
        }
        Command::Viz(VizCommand::Eval { eval, data, split, out, per_scenario }) => {
            print!("{}", crate::viz::viz_run(&eval, &data, split, &out, per_scenario)?);
            Ok(())
        }
        Command::Viz(VizCommand::Sim { sim, data, out, per_scenario, panels }) => {
            print!("{}", crate::viz::viz_sim(&sim, data.as_deref(), &out, per_scenario, panels)?);
            Ok(())
        }
        Command::Codebook(CodebookCommand::Fit { cfg, data, out_file, export_points }) => {
            let cfg = cfg.load()?;
            print!("{}", crate::codebook::run_fit(&cfg, &data, &out_file, export_points.as_deref())?);
            Ok(())
        }
        Command::Train(TrainCommand::Lwm { run }) => {
            let cfg = run.cfg.load()?;
            let _lock = DirLock::acquire(&run.out)?;
            print!("{}", crate::train::lwm::run(&cfg, &run.data, &run.out, run.resume)?.summary());
            Ok(())
        }
        Command::Train(TrainCommand::Vit { run }) => {
            let cfg = run.cfg.load()?;
            let _lock = DirLock::acquire(&run.out)?;
            print!("{}", crate::train::vit::run(&cfg, &run.data, &run.out, run.resume)?.summary());
            Ok(())
        }
        Command::Train(TrainCommand::Stage0 { run, variant, codebook, lwm_dir, vit_dir, init }) => train_sft(
            &run,
            crate::train::stages::SftArgs {
                stage: 0,
                variant,
                data: &run.data,
                out: &run.out,
                codebook: &codebook,
                lwm_dir: lwm_dir.as_deref(),
                vit_dir: vit_dir.as_deref(),
                init: init.as_deref(),
                teacher: None,
                resume: run.resume,
            },
        ),
        Command::Train(TrainCommand::Stage1 { run, codebook, init, teacher, lwm_dir }) => train_sft(
            &run,
            crate::train::stages::SftArgs {
                stage: 1,
                variant: Variant::Latent,
                data: &run.data,
                out: &run.out,
                codebook: &codebook,
                lwm_dir: lwm_dir.as_deref(),
                vit_dir: None,
                init: Some(&init),
                teacher: teacher.as_deref(),
                resume: run.resume,
            },
        ),
        Command::Train(TrainCommand::Stage2 { run, init, variant, codebook }) => {
            let cfg = run.cfg.load()?;
            let _lock = DirLock::acquire(&run.out)?;
            let args = crate::train::stages::GrpoArgs {
                init: &init,
                variant,
                data: &run.data,
                out: &run.out,
                codebook: codebook.as_deref(),
                resume: run.resume,
            };
            print!("{}", crate::train::stages::run_grpo(&cfg, &args)?);
            Ok(())
        }
        Command::Train(TrainCommand::Privileged { run, inputs }) => {
            let cfg = run.cfg.load()?;
            let _lock = DirLock::acquire(&run.out)?;
            let args = crate::train::privileged::PrivilegedArgs {
                inputs,
                data: &run.data,
                out: &run.out,
                resume: run.resume,
            };
            print!("{}", crate::train::privileged::run_privileged(&cfg, &args)?);
            Ok(())
        }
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
            let sets = cfg.cfg.sets.clone();
            let cfg = cfg.load()?;
            let args = crate::eval::evaluate::EvalArgs {
                data: &data,
                split,
                planner: eval_planner(planner, run.as_deref(), predictions.as_deref(), lwm)?,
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
        Command::Predictions(PredictionsCommand::FromExport { export, out_file, name }) => {
            print!("{}", crate::eval::predictions::run_from_export(&export, &out_file, name.as_deref())?);
            Ok(())
        }
        Command::TextTokenizer(TextTokenizerCommand::Fit { cfg, data, out_file }) => {
            let cfg = cfg.load()?;
            print!("{}", crate::text::tokenizer::run_fit(&cfg, &data, &out_file)?);
            Ok(())
        }
        Command::Report { cfg, inputs, out: dir, timings, force } => {
            let (out, figures) = (dir.join("RESULTS.md"), dir.join("results"));
            if out.exists() && !force && !crate::lock::is_run_dir(&dir) {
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
            let sets = cfg.cfg.sets.clone();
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
            let path = cfg.cfg.config.clone().expect("clap requires --config");
            let sets = cfg.cfg.all_sets(cfg.device);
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
        Command::Weights(WeightsCommand::Inspect { dir, inputs, out_file, device }) => {
            let dev = device.open()?;
            print!("{}", crate::model::hf::inspect(&dir, &dev)?);
            if let (Some(i), Some(o)) = (inputs, out_file) {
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
        eval_planner(kind, leak(run), leak(preds), LwmSource::Pred)
    }

    #[test]
    fn eval_planner_cross_flag_checks() {
        let p = planner(PlannerKind::File, None, Some("p.safetensors")).unwrap();
        assert_eq!(p, EvalPlanner::File { predictions: Path::new("p.safetensors") });
        for k in [PlannerKind::Gt, PlannerKind::ConstantVelocity, PlannerKind::Model] {
            let e = planner(k, Some("run"), Some("p.safetensors")).unwrap_err().to_string();
            assert!(e.contains("--predictions is for --planner file"), "{e}");
        }
        let e = planner(PlannerKind::File, Some("run"), Some("p.safetensors")).unwrap_err().to_string();
        assert!(e.contains("--run is for --planner model") && e.contains("file"), "{e}");
        let e = planner(PlannerKind::Gt, Some("run"), None).unwrap_err().to_string();
        assert!(e.contains("--run is for --planner model") && e.contains("gt"), "{e}");
        assert_eq!(planner(PlannerKind::Gt, None, None).unwrap(), EvalPlanner::Reference(PlannerKind::Gt));
        assert!(matches!(planner(PlannerKind::Model, Some("run"), None).unwrap(), EvalPlanner::Model { .. }));
    }
}
