//! The stage entry points: Stage 0/1 (supervised, [`run_sft`]) and Stage 2 (GRPO, [`run_grpo`])
//! build or load the model ([`crate::run`]), write `run.json` and train through the runner.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::Device;

use super::bank::{self, BankMeta, Teacher};
use super::grpo::{Grpo, LatentPolicy, TextPolicy, ValSampling};
use super::runner::Runner;
use super::sft::{gt_codes, Sft, Stage1Opts};
use crate::codebook::Codebook;
use crate::config::Config;
use crate::data::{Clip, Dataset};
use crate::lwm::LatentWorldModel;
use crate::model::sequence::{Layout, Variant};
use crate::nn::params::Params;
use crate::run::checkpoint::config_diff;
use crate::run::{build, device, image_geometry, load_run, load_weights_from_run, spec, RunInfo, RUN_INFO};

/// Everything `lcdrive train stage0|stage1` is given.
pub struct SftArgs<'a> {
    /// 0 or 1.
    pub stage: u8,
    pub variant: Variant,
    pub data: &'a Path,
    pub out: &'a Path,
    pub codebook: &'a Path,
    /// Pretrained LWM (`train lwm` output); without it the LWM starts from scratch.
    pub lwm_dir: Option<&'a Path>,
    /// Pretrained ViT (`train vit` output); required for Stage 0 when the ViT is frozen.
    pub vit_dir: Option<&'a Path>,
    /// Initialise from this run's newest checkpoint (Stage 1: the Stage-0 run).
    pub init: Option<&'a Path>,
    /// The frozen Stage-0 run that samples the proposal bank (Stage 1; defaults to `init`).
    pub teacher: Option<&'a Path>,
    pub resume: bool,
}

impl<'a> SftArgs<'a> {
    /// A fresh run of `stage`/`variant` on `data` into `out`: no pretrained LWM, no init, no
    /// teacher, no resume (set those fields where they apply).
    pub fn new(stage: u8, variant: Variant, data: &'a Path, out: &'a Path, codebook: &'a Path) -> Self {
        SftArgs {
            stage,
            variant,
            data,
            out,
            codebook,
            lwm_dir: None,
            vit_dir: None,
            init: None,
            teacher: None,
            resume: false,
        }
    }
}

/// Load train and val clips (val truncated to `train.val_clips` when > 0).
pub fn load_data(cfg: &Config, data: &Path) -> Result<(Vec<Clip>, Vec<Clip>)> {
    let ds = Dataset::open_with(data, &cfg.data.limits)?;
    let train = ds.load_split("train")?;
    let mut val = ds.load_split("val")?;
    if cfg.train.val_clips > 0 {
        val.truncate(cfg.train.val_clips);
    }
    Ok((train, val))
}

/// Train Stage 0 (`none`, `lwm0`) or Stage 1 (`latent`). Returns a short summary.
pub fn run_sft(cfg: &Config, a: &SftArgs) -> Result<String> {
    let (stage_name, run_cfg) = match (a.stage, a.variant) {
        (0, Variant::None | Variant::Lwm0 | Variant::Text) => ("0", &cfg.train.stage0),
        (1, Variant::Latent) => ("1", &cfg.train.stage1),
        (0, v) | (1, v) => bail!(
            "stage {} does not train variant `{}` (stage 0: none | lwm0 | text; stage 1: latent)",
            a.stage,
            v.name()
        ),
        (s, _) => bail!("run_sft: stage {s}"),
    };
    run_cfg.validate(&format!("train.stage{stage_name}"))?;
    if a.stage == 1 && a.init.is_none() {
        bail!("stage 1 starts from a Stage-0 model: pass --init RUN_DIR");
    }
    let dev = device(cfg)?;
    let (train, val) = load_data(cfg, a.data)?;
    let (images_per_clip, image_hw) = image_geometry(&train, "train split")?;
    let cb = Codebook::load(a.codebook)?;
    let mut spec = spec(cfg, cb.k(), images_per_clip, image_hw);
    let text_tok = if a.variant == Variant::Text {
        let path = cfg.text.tokenizer.as_deref().context(
            "key `text.tokenizer`: the text variant needs a tokenizer.json (`lcdrive text-tokenizer fit --data DIR \
             --out-file FILE`, or any local HF tokenizer)",
        )?;
        let tok = crate::text::TextTokenizer::load(path)?;
        spec.text_vocab = tok.vocab_size();
        Some((path, tok))
    } else {
        None
    };
    let mut model = build(cfg, &spec, &dev)?;
    match (a.vit_dir, a.init) {
        (Some(_), Some(_)) => bail!("--vit-dir and --init: the ViT comes with the --init run"),
        (Some(dir), None) => crate::train::vit::load_into(dir, &cfg.model.vit, &model.varmap)?,
        (None, None) if !cfg.vit.trainable && cfg.vla.cameras => bail!(
            "key `vit.trainable` is false: Stage 0 needs the pretrained ViT (--vit-dir DIR, the output of `lcdrive \
             train vit`)"
        ),
        _ => {}
    }
    if let Some(dir) = a.lwm_dir {
        let saved = LatentWorldModel::load_config(dir)?;
        let arch = |c: &crate::config::LwmConfig| {
            (c.d_lwm, c.agents, c.queries, c.mlp_blocks, c.compressor_layers, c.heads, c.ffn_mult)
        };
        if arch(&saved) != arch(&cfg.lwm) {
            bail!(
                "{}: the pretrained LWM has (d_lwm, agents, queries, mlp_blocks, compressor_layers, heads, \
                 ffn_mult) = {:?}, this run's [lwm] {:?}",
                dir.display(),
                arch(&saved),
                arch(&cfg.lwm)
            );
        }
        LatentWorldModel::load_weights(dir, &model.varmap)?;
    }
    if let Some(init) = a.init {
        let step = load_init(&model, cfg, init, &dev)?;
        eprintln!("initialised from {} (step {step})", init.display());
    }
    let lwm_prefix = format!("{}.", crate::lwm::PREFIX);
    let (params, frozen): (Params, Params) =
        crate::nn::params::sorted_params(&model.varmap).into_iter().partition(|(n, _)| {
            if n.starts_with("vit.") {
                // Frozen, or unused without cameras.
                cfg.vit.trainable && cfg.vla.cameras
            } else if text_tok.is_some() {
                // The LWM and the VLA's LWM input/head have no part in the text layout.
                !n.starts_with(&lwm_prefix) && !n.starts_with("vla.lwm_")
            } else {
                cfg.train.train_lwm || !n.starts_with(&lwm_prefix)
            }
        });
    let stage = match &text_tok {
        Some(_) => format!("{stage_name}-text"),
        None => format!("{stage_name}-{}", a.variant.name()),
    };
    // Everything that can refuse the command (a checkpoint this config cannot resume, checkpoints
    // without --resume, a wrong teacher) runs before the first write: a refused command leaves
    // the run directory as it was.
    let mut runner =
        Runner::new(a.out, &stage, run_cfg, cfg, params, train.len(), a.resume)?.with_frozen(frozen)?;
    let info = RunInfo {
        stage: stage_name.into(),
        variant: a.variant,
        codebook: std::fs::canonicalize(a.codebook)?,
        codebook_hash: cb.meta.data_hash.clone(),
        images_per_clip,
        image_hw,
        config: toml::to_string(cfg)?,
        init: a.init.map(std::fs::canonicalize).transpose()?,
    };
    if runner.step > 0 {
        info.check_resumes(a.out)?;
    }
    if !cfg.vit.trainable && cfg.vla.cameras {
        attach_feature_cache(&mut model.vla, &[&train, &val], images_per_clip, &dev)?;
    }
    let mut bank_note = String::new();
    let mut obj: Box<dyn super::runner::Objective + '_> = match &text_tok {
        Some((_, tok)) => {
            let rows = |clips: &[Clip], what: &str| -> Result<Vec<crate::text::TextRow>> {
                let (rows, empty, cut) =
                    crate::text::tokenizer::text_rows(tok, clips, cfg.text.max_len, cfg.text.rationale)?;
                if empty + cut > 0 {
                    eprintln!(
                        "{what}: {empty} clips without rationale, {cut} cut at text.max_len = {}",
                        cfg.text.max_len
                    );
                }
                Ok(rows)
            };
            Box::new(super::sft::TextSft {
                vla: &model.vla,
                train: &train,
                val: &val,
                train_codes: gt_codes(&cb, &train),
                val_codes: gt_codes(&cb, &val),
                train_text: rows(&train, "train split")?,
                val_text: rows(&val, "val split")?,
                text_weight: cfg.text.loss_weight,
                val_batch: cfg.train.val_batch,
                val_ade_clips: cfg.train.val_ade_clips,
                codebook: &cb,
                tokenizer: tok,
                max_len: cfg.text.max_len,
                token_noise: cfg.train.token_noise,
            })
        }
        None => {
            let layout = spec.layout_spec(a.variant, 0).build(&spec.vocab());
            let bank = if a.stage == 1 {
                let (bank, path, reused) = proposal_bank(cfg, a, &train, &dev)?;
                bank_note = format!(
                    "  proposal bank {} {}\n",
                    if reused { "reused:" } else { "built:" },
                    path.display()
                );
                Some(bank)
            } else {
                None
            };
            Box::new(Sft {
                vla: &model.vla,
                lwm: if a.variant.uses_lwm() { Some(&model.lwm) } else { None },
                codebook: &cb,
                layout,
                train: &train,
                val: &val,
                train_codes: gt_codes(&cb, &train),
                val_codes: gt_codes(&cb, &val),
                bank,
                stage1: Stage1Opts {
                    lambda: cfg.train.lambda_lwm,
                    lwm_loss: cfg.train.lwm_loss,
                    proposal_ce: cfg.train.proposal_ce_weight,
                    stop_grad_targets: cfg.train.stop_grad_targets,
                },
                val_batch: cfg.train.val_batch,
                val_ade_clips: cfg.train.val_ade_clips,
                token_noise: cfg.train.token_noise,
            })
        }
    };
    std::fs::create_dir_all(a.out)?;
    if let Some((path, _)) = &text_tok {
        // The run keeps the exact file it was trained with.
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        crate::fsutil::atomic_write(&a.out.join(crate::text::tokenizer::RUN_TOKENIZER), &bytes)?;
    }
    crate::fsutil::atomic_write(&a.out.join(RUN_INFO), serde_json::to_string_pretty(&info)?.as_bytes())?;
    let v = runner.run(obj.as_mut())?;
    Ok(summary(&stage, &runner, train.len(), a.out, &bank_note, &v))
}

/// Compute the frozen ViT's features of every clip of `sets` once, for every step to share.
fn attach_feature_cache(
    vla: &mut crate::model::vla::Vla,
    sets: &[&[Clip]],
    images_per_clip: usize,
    dev: &Device,
) -> Result<()> {
    let t = std::time::Instant::now();
    let clips: Vec<&Clip> = sets.iter().flat_map(|s| s.iter()).collect();
    let cache = crate::model::vla::FeatureCache::build(&vla.vit, &clips, images_per_clip, 64, dev)?;
    eprintln!("frozen ViT: features of {} clips cached in {:.1} s", cache.len(), t.elapsed().as_secs_f64());
    vla.set_feature_cache(cache);
    Ok(())
}

/// What a training command prints at the end.
fn summary(
    stage: &str,
    runner: &Runner,
    clips: usize,
    out: &Path,
    note: &str,
    val: &std::collections::BTreeMap<String, f64>,
) -> String {
    let mut s = format!("stage {stage}: {} steps on {clips} clips → {}\n{note}", runner.step, out.display());
    for (k, x) in val {
        s.push_str(&format!("  val {k}: {x:.4}\n"));
    }
    s
}

/// The Stage-1 proposal bank: B samples per training clip from the frozen teacher run, stored
/// in the teacher's run directory (reused by every Stage-1 run with the same teacher, data, B,
/// sampling and seed; K only slices it).
fn proposal_bank(
    cfg: &Config,
    a: &SftArgs,
    train: &[Clip],
    dev: &Device,
) -> Result<(Vec<Vec<Vec<u32>>>, PathBuf, bool)> {
    let teacher_dir = a.teacher.or(a.init).expect("checked: stage 1 has --init");
    let (tm, tinfo, tcb) = load_run(teacher_dir, dev)?;
    if tinfo.variant == Variant::Latent {
        bail!(
            "{}: the proposal teacher must be a non-reasoning Stage-0 run (none | lwm0)",
            teacher_dir.display()
        );
    }
    let latest =
        crate::run::checkpoint::list(teacher_dir)?.last().copied().context("teacher has no checkpoint")?;
    let wpath = crate::run::checkpoint::checkpoints_dir(teacher_dir)
        .join(format!("step_{latest:07}"))
        .join("weights.safetensors");
    let teacher_hash = crate::fsutil::sha256_hex(&std::fs::read(&wpath)?);
    let meta = BankMeta {
        teacher_hash,
        teacher_variant: tinfo.variant.name().into(),
        k: crate::model::sequence::TRAJ_LEN / crate::model::sequence::BLOCK,
        b: cfg.vla.b,
        temperature: cfg.sampling.temperature,
        top_p: cfg.sampling.top_p,
        seed: cfg.seed,
        data_hash: bank::clip_ids_hash(train),
    };
    let key = crate::fsutil::sha256_hex(serde_json::to_string(&meta)?.as_bytes());
    let path = teacher_dir.join("proposal_bank").join(format!("{}.safetensors", &key[..16]));
    let tspec = tm.vla.spec.clone();
    let tlayout: Layout = tspec.layout_spec(tinfo.variant, 0).build(&tspec.vocab());
    let (bank, reused) = bank::build_or_load(
        &path,
        &meta,
        &Teacher { vla: &tm.vla, layout: &tlayout, lwm: Some(&tm.lwm), code_deltas: &tcb.deltas },
        train,
    )?;
    Ok((bank, path, reused))
}

/// Everything `lcdrive train stage2` is given.
pub struct GrpoArgs<'a> {
    /// The Stage-0 (`none`, `lwm0`) or Stage-1 (`latent`) run to improve; also the KL reference.
    pub init: &'a Path,
    /// Defaults to the init run's variant.
    pub variant: Option<Variant>,
    pub data: &'a Path,
    pub out: &'a Path,
    /// Optional: must be the codebook the init run speaks.
    pub codebook: Option<&'a Path>,
    pub resume: bool,
}

/// The `[lwm]` keys that fix the LWM's shape (and what its tokens mean).
const LWM_ARCH: [&str; 8] =
    ["d_lwm", "agents", "queries", "mlp_blocks", "compressor_layers", "heads", "ffn_mult", "horizon"];

/// The parts of a config that fix the model's shape; Stage 2 must keep its init run's.
fn architecture_mismatch(now: &Config, init: &Config) -> Option<&'static str> {
    let lwm_arch = |c: &crate::config::LwmConfig| {
        (c.d_lwm, c.agents, c.queries, c.mlp_blocks, c.compressor_layers, c.heads, c.ffn_mult, c.horizon)
    };
    if now.model != init.model {
        Some("[model]")
    } else if now.vla != init.vla {
        Some("[vla]")
    } else if lwm_arch(&now.lwm) != lwm_arch(&init.lwm) {
        Some("[lwm]")
    } else {
        None
    }
}

/// The keys of `[model]`, `[vla]` and the LWM's architecture whose values differ between the
/// init run's config and this one, as "`key`: init run A vs now B".
fn architecture_diffs(now: &Config, init: &Config) -> Result<Vec<String>> {
    let diffs = config_diff(&toml::Value::try_from(init)?, &toml::Value::try_from(now)?);
    Ok(diffs
        .into_iter()
        .filter(|d| {
            d.key.starts_with("model.")
                || d.key.starts_with("vla.")
                || d.key.strip_prefix("lwm.").is_some_and(|k| LWM_ARCH.contains(&k))
        })
        .map(|d| d.describe("init run"))
        .collect())
}

/// Fill the model from the newest checkpoint of the `--init` run. When its weights do not fit,
/// the error names each architecture key the two configs disagree on, with both values.
fn load_init(model: &crate::run::Model, cfg: &Config, init: &Path, dev: &Device) -> Result<u64> {
    load_weights_from_run(&model.varmap, init, dev).map_err(|e| {
        let diffs = RunInfo::read(init)
            .and_then(|i| i.config())
            .and_then(|old| architecture_diffs(cfg, &old))
            .unwrap_or_default();
        if diffs.is_empty() {
            e
        } else {
            e.context(format!(
                "--init {}: the run was trained with another model ({RUN_INFO}): {}",
                init.display(),
                diffs.join("; ")
            ))
        }
    })
}

/// Stage 2: GRPO from a trained run (paper §3.3). The VLA learns except f_phi (its LWM head gets
/// no gradient: LWM positions are fixed inputs); the LWM encoder stays frozen. Both are still
/// checkpointed so the run directory holds the whole model.
pub fn run_grpo(cfg: &Config, a: &GrpoArgs) -> Result<String> {
    let run_cfg = &cfg.train.stage2;
    run_cfg.validate("train.stage2")?;
    let g = &cfg.grpo;
    let per_update = run_cfg.batch * run_cfg.accum.max(1) * g.group;
    if per_update != g.completions_per_update {
        bail!(
            "key `grpo.completions_per_update` = {} but train.stage2.batch × accum × grpo.group = {} × {} × {} = \
             {per_update}",
            g.completions_per_update,
            run_cfg.batch,
            run_cfg.accum.max(1),
            g.group
        );
    }
    let dev = device(cfg)?;
    let (mut model, info, cb) = load_run(a.init, &dev)?;
    let init_cfg = info.config()?;
    if let Some(section) = architecture_mismatch(cfg, &init_cfg) {
        bail!(
            "{}: this config's {section} differs from the one the init run was trained with (see its {RUN_INFO}): {}",
            a.init.display(),
            architecture_diffs(cfg, &init_cfg)?.join("; ")
        );
    }
    if let Some(p) = a.codebook {
        let given = Codebook::load(p)?;
        if given.meta.data_hash != cb.meta.data_hash {
            bail!(
                "--codebook {}: not the codebook {} was trained with ({})",
                p.display(),
                a.init.display(),
                info.codebook.display()
            );
        }
    }
    let variant = a.variant.unwrap_or(info.variant);
    if variant != info.variant {
        bail!(
            "{}: a `{}` run cannot be trained as `{}` in stage 2",
            a.init.display(),
            info.variant.name(),
            variant.name()
        );
    }
    let (train, val) = load_data(cfg, a.data)?;
    let (images_per_clip, image_hw) = image_geometry(&train, "train split")?;
    if (images_per_clip, image_hw) != (info.images_per_clip, info.image_hw) {
        bail!(
            "{}: the model was built for {} images of {:?} per clip, {} has {} of {:?}",
            a.init.display(),
            info.images_per_clip,
            info.image_hw,
            a.data.display(),
            images_per_clip,
            image_hw
        );
    }
    let vit_frozen = !cfg.vit.trainable || !cfg.vla.cameras;
    if vit_frozen && cfg.vla.cameras {
        attach_feature_cache(&mut model.vla, &[&train, &val], images_per_clip, &dev)?;
    }
    let reference = if g.kl_coef > 0.0 { Some(load_run(a.init, &dev)?.0) } else { None };
    let run_info = RunInfo {
        stage: "2".into(),
        variant,
        config: toml::to_string(cfg)?,
        init: Some(std::fs::canonicalize(a.init)?),
        ..info
    };

    let deltas = cb.deltas.clone();
    let val_sampling = ValSampling {
        temperature: cfg.sampling.temperature,
        top_p: cfg.sampling.top_p,
        samples: cfg.eval.samples,
        seed: cfg.seed,
        chunk: cfg.train.val_batch,
    };
    let text_tok = if variant == Variant::Text {
        let tok = crate::text::tokenizer::load_run_tokenizer(a.init)?;
        let bytes = std::fs::read(a.init.join(crate::text::tokenizer::RUN_TOKENIZER))?;
        Some((tok, bytes))
    } else {
        None
    };
    let mut obj: Box<dyn super::runner::Objective + '_> = match &text_tok {
        // Text CoT: the sampled text (up to text.max_len tokens) is part of the completion.
        Some((tok, _)) => Box::new(Grpo::new(
            TextPolicy {
                vla: &model.vla,
                tok,
                reference: reference.as_ref().map(|m| &m.vla),
                max_len: cfg.text.max_len,
                mean_text: 0,
            },
            &deltas,
            &train,
            &val,
            g.clone(),
            val_sampling,
        )),
        None => Box::new(Grpo::new(
            LatentPolicy::new(
                &model.vla,
                variant,
                Some(&model.lwm),
                reference.as_ref().map(|m| &m.vla),
                &deltas,
                g,
            )?,
            &deltas,
            &train,
            &val,
            g.clone(),
            val_sampling,
        )),
    };
    // f_phi gets no gradient (LWM positions are fixed inputs); the text layout has no LWM at all.
    let frozen_vla = if variant == Variant::Text { "vla.lwm_" } else { "vla.lwm_head" };
    let (params, frozen): (Params, Params) =
        crate::nn::params::sorted_params(&model.varmap).into_iter().partition(|(n, _)| {
            !n.starts_with(&format!("{}.", crate::lwm::PREFIX))
                && !n.starts_with(frozen_vla)
                && !(vit_frozen && n.starts_with("vit."))
        });
    let stage = format!("2-{}", variant.name());
    // The runner's checks (a checkpoint this config cannot resume, checkpoints without --resume)
    // come before the first write: a refused command leaves the run directory as it was.
    let mut runner =
        Runner::new(a.out, &stage, run_cfg, cfg, params, train.len(), a.resume)?.with_frozen(frozen)?;
    if runner.step > 0 {
        run_info.check_resumes(a.out)?;
    }
    std::fs::create_dir_all(a.out)?;
    if let Some((_, bytes)) = &text_tok {
        crate::fsutil::atomic_write(&a.out.join(crate::text::tokenizer::RUN_TOKENIZER), bytes)?;
    }
    crate::fsutil::atomic_write(&a.out.join(RUN_INFO), serde_json::to_string_pretty(&run_info)?.as_bytes())?;
    let v = runner.run(obj.as_mut())?;
    let note = match (variant, g.lwm) {
        (Variant::Text, _) => "  GRPO rollouts with sampled text\n",
        (_, crate::config::LwmSource::Pred) => "  GRPO rollouts with predicted LWM tokens\n",
        (_, crate::config::LwmSource::Gt) => "  GRPO rollouts with GT LWM tokens\n",
    };
    Ok(summary(&stage, &runner, train.len(), a.out, note, &v))
}
