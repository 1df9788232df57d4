//! The Stage-1 proposal bank (paper §3.3, App. A.2): for every training clip the *frozen* Stage-0
//! model samples B trajectories (temperature 0.6, top-p 0.98); their first K·10 tokens become the
//! proposal blocks the latent-CoT model imitates. Built once, written to disk, and reused by any
//! later run whose teacher, data, (K, B), sampling and seed match.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::config::LwmSource;
use crate::data::Clip;
use crate::geometry::Pose2;
use crate::lwm::LatentWorldModel;
use crate::model::generate::{generate, GenInputs};
use crate::model::inputs::ego_batch;
use crate::model::sampling::Sampler;
use crate::model::sequence::{Layout, BLOCK};
use crate::model::vla::Vla;

/// Clips per teacher batch while building a bank.
const BATCH: usize = 32;

/// What a bank was built from; a bank is reused only when this matches exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BankMeta {
    /// sha256 of the teacher checkpoint's weights file.
    pub teacher_hash: String,
    pub teacher_variant: String,
    pub k: usize,
    pub b: usize,
    pub temperature: f64,
    pub top_p: f64,
    pub seed: u64,
    /// sha256 over the training clip ids, in order.
    pub data_hash: String,
}

pub fn clip_ids_hash(clips: &[Clip]) -> String {
    let s: String = clips.iter().map(|c| format!("{}\n", c.id)).collect();
    crate::fsutil::sha256_hex(s.as_bytes())
}

fn read(path: &Path) -> Result<(BankMeta, Vec<Vec<Vec<u32>>>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let st = SafeTensors::deserialize(&bytes)
        .with_context(|| format!("{}: not a safetensors file", path.display()))?;
    let (_, header) = SafeTensors::read_metadata(&bytes)?;
    let meta: BankMeta = serde_json::from_str(
        header.metadata().as_ref().and_then(|m| m.get("lcdrive_bank")).context("no lcdrive_bank metadata")?,
    )
    .with_context(|| format!("{}: bank metadata", path.display()))?;
    let t = st.tensor("codes").with_context(|| format!("{}: no `codes` tensor", path.display()))?;
    let s = t.shape();
    if t.dtype() != Dtype::U32 || s.len() != 3 || s[1] != meta.b || s[2] != meta.k * BLOCK {
        bail!(
            "{}: `codes` is {:?} {:?}, expected U32 [N, {}, {}]",
            path.display(),
            t.dtype(),
            s,
            meta.b,
            meta.k * BLOCK
        );
    }
    let v: Vec<u32> =
        t.data().chunks_exact(4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    let per = meta.b * meta.k * BLOCK;
    let rows = v.chunks(per).map(|c| c.chunks(meta.k * BLOCK).map(|r| r.to_vec()).collect()).collect();
    Ok((meta, rows))
}

fn write(path: &Path, meta: &BankMeta, bank: &[Vec<Vec<u32>>]) -> Result<()> {
    let data: Vec<u8> = bank.iter().flatten().flatten().flat_map(|c| c.to_le_bytes()).collect();
    let view = TensorView::new(Dtype::U32, vec![bank.len(), meta.b, meta.k * BLOCK], &data)?;
    let info = HashMap::from([("lcdrive_bank".to_string(), serde_json::to_string(meta)?)]);
    let bytes = safetensors::serialize([("codes", view)], Some(info))?;
    crate::fsutil::atomic_write(path, &bytes)
}

/// Everything needed to sample proposals from the frozen teacher.
pub struct Teacher<'a> {
    pub vla: &'a Vla,
    pub layout: &'a Layout,
    pub lwm: Option<&'a LatentWorldModel>,
    /// The codebook's Δ-poses (the teacher's closed-loop rollout).
    pub code_deltas: &'a [Pose2],
}

/// Load the bank at `path` if its metadata matches `meta`, else build it and write it.
/// Returns `bank[clip][branch]` = K·10 codes, and whether it was reused.
pub fn build_or_load(
    path: &Path,
    meta: &BankMeta,
    teacher: &Teacher,
    clips: &[Clip],
) -> Result<(Vec<Vec<Vec<u32>>>, bool)> {
    if path.exists() {
        match read(path) {
            Ok((m, bank)) if &m == meta && bank.len() == clips.len() => return Ok((bank, true)),
            Ok(_) => eprintln!(
                "proposal bank {}: built for another teacher/data/config; rebuilding",
                path.display()
            ),
            Err(e) => eprintln!("proposal bank {}: unreadable ({e:#}); rebuilding", path.display()),
        }
    }
    let bank = sample(meta, teacher, clips, BATCH)?;
    write(path, meta, &bank)?;
    Ok((bank, false))
}

/// `bank[clip][branch]`: the teacher's samples, `batch` clips per decoder batch.
fn sample(meta: &BankMeta, teacher: &Teacher, clips: &[Clip], batch: usize) -> Result<Vec<Vec<Vec<u32>>>> {
    let dev = teacher.vla.device().clone();
    let pb = indicatif::ProgressBar::new(clips.len() as u64);
    pb.set_message("proposal bank");
    let mut bank = Vec::with_capacity(clips.len());
    // Clips are sampled batch at a time (per-op overhead dominates a small model's decode step),
    // each completion from its own stream, so the bank does not depend on the batch size.
    for (chunk_i, chunk) in clips.chunks(batch.max(1)).enumerate() {
        let refs: Vec<&Clip> = chunk.iter().collect();
        let streams = (0..chunk.len())
            .flat_map(|j| {
                let clip_i = (chunk_i * batch + j) as u64;
                (0..meta.b).map(move |s| {
                    crate::rng::rng_for(meta.seed, "proposal-bank", clip_i * meta.b as u64 + s as u64)
                })
            })
            .collect();
        let mut sampler = Sampler::per_row(meta.temperature, meta.top_p, streams);
        let images = teacher.vla.vision_batch(&refs)?;
        let ego = ego_batch(&refs, &teacher.vla.spec.vla, &dev)?;
        let rolls = generate(
            teacher.vla,
            &GenInputs {
                layout: teacher.layout,
                clips: &refs,
                images: &images,
                ego: &ego,
                samples: meta.b,
                source: LwmSource::Gt,
                lwm: teacher.lwm,
                code_deltas: teacher.code_deltas,
                rewrite: None,
            },
            &mut sampler,
        )
        .with_context(|| format!("proposal bank: clips {} … {}", chunk[0].id, chunk[chunk.len() - 1].id))?;
        // Rollouts are clip-major: clip j's B completions are rows j·B … j·B + B − 1.
        for per_clip in rolls.chunks(meta.b) {
            bank.push(per_clip.iter().map(|r| r.codes[..meta.k * BLOCK].to_vec()).collect());
        }
        pb.inc(chunk.len() as u64);
    }
    pb.finish_and_clear();
    Ok(bank)
}
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_meta_check() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("bank.safetensors");
        let meta = BankMeta {
            teacher_hash: "abc".into(),
            teacher_variant: "lwm0".into(),
            k: 2,
            b: 2,
            temperature: 0.6,
            top_p: 0.98,
            seed: 1,
            data_hash: "d".into(),
        };
        let bank: Vec<Vec<Vec<u32>>> = (0..3)
            .map(|c| (0..2).map(|b| (0..20).map(|j| (c * 100 + b * 20 + j) as u32).collect()).collect())
            .collect();
        write(&p, &meta, &bank).unwrap();
        let (m, back) = read(&p).unwrap();
        assert_eq!(m, meta);
        assert_eq!(back, bank);
    }

    /// Each completion has its own stream, so the bank is the same whatever the batch size.
    #[test]
    fn bank_does_not_depend_on_the_batch() {
        let t = crate::model::generate::tests::tiny();
        let layout =
            t.vla.spec.layout_spec(crate::model::sequence::Variant::Lwm0, 0).build(&t.vla.spec.vocab());
        let teacher = Teacher { vla: &t.vla, layout: &layout, lwm: Some(&t.lwm), code_deltas: &t.deltas };
        let meta = BankMeta {
            teacher_hash: "t".into(),
            teacher_variant: "lwm0".into(),
            k: 2,
            b: 3,
            temperature: 1.0,
            top_p: 1.0,
            seed: 5,
            data_hash: "d".into(),
        };
        let clips: Vec<Clip> = t.clips.iter().chain(&t.clips).chain(&t.clips[..1]).cloned().collect();
        let one = sample(&meta, &teacher, &clips, 1).unwrap();
        assert_eq!(one.len(), 5);
        assert!(one.iter().all(|c| c.len() == 3 && c.iter().all(|r| r.len() == 2 * BLOCK)));
        // Samples differ between branches (not one stream copied B times).
        assert!(one[0][0] != one[0][1] || one[0][1] != one[0][2]);
        assert_eq!(sample(&meta, &teacher, &clips, 2).unwrap(), one);
        assert_eq!(sample(&meta, &teacher, &clips, 32).unwrap(), one);
    }
}
