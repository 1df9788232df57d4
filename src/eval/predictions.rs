//! Predictions made elsewhere: `lcdrive eval --planner file --predictions FILE` scores
//! trajectories another program (a PyTorch planner, a script) wrote, with this crate's metrics,
//! into the same eval.json as any planner.
//!
//! The file is safetensors:
//!
//! - tensor `trajectories`, F32 (or F64) `[clips, samples, 64, 3]`: x, y (m) and yaw (rad) of the
//!   ego rear axle at t0+0.1 … t0+6.4 s, in the rig frame at t0 (x forward, y left, yaw
//!   counter-clockwise; the t0 pose itself is not stored);
//! - optional tensor `proposals`, same dtype, `[clips, samples, branches, steps, 3]`
//!   (1 ≤ steps ≤ 64): per sample, the proposal rollouts of a reasoning planner from t0, in the
//!   same frame; with them the App.-B reasoning analysis is computed as for latent-CoT rows;
//! - metadata `clip_ids` (required): a JSON list of the clips' ids (strings), in the order of the
//!   tensors' first axis; `planner` (optional): the row's name (default: the file's stem), shown
//!   as `file:NAME`; `frame` (optional): if present it must be `rig_t0`. Other metadata entries
//!   (e.g. `format: pt` from `safetensors.torch`) are ignored; other tensors are errors.
//!
//! The reader checks dtypes, shapes, unique ids, finiteness and the frame (every step, the first
//! from the rig origin, moves at most [`MAX_STEP_M`] — trajectories in map or world coordinates,
//! or in centimetres, fail this), and the evaluator checks the ids
//! against the split: an id the split does not have, or an evaluated clip the file lacks, is an
//! error that names them. The sample count is the file's (eval.samples is not used).
//!
//! `lcdrive predictions from-export EXPORT.json --out-file FILE` turns an `lcdrive eval --export` file
//! of any planner into this format (F64, so scoring it reproduces the evaluation exactly).
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use serde_json::json;

use super::planner::{Plan, Planner};
use crate::data::clip::{Clip, FUT};
use crate::geometry::Pose2;
use crate::rng::Rng;

/// The `frame` metadata value (the only frame accepted).
pub const FRAME: &str = "rig_t0";

/// The largest distance (m) one 0.1 s step may move (100 m/s), the first step from the origin.
pub const MAX_STEP_M: f64 = 10.0;

/// Trajectories (and proposals) of several clips, as read from or written to a predictions file.
#[derive(Debug, Clone, PartialEq)]
pub struct Predictions {
    /// The row's name (metadata `planner`).
    pub planner: String,
    pub ids: Vec<String>,
    /// `[clip][sample][step]`, 64 steps.
    pub trajectories: Vec<Vec<Vec<Pose2>>>,
    /// `[clip][sample][branch][step]`; empty when the file has no proposals.
    pub proposals: Vec<Vec<Vec<Vec<Pose2>>>>,
}

fn shorten(ids: &[&str]) -> String {
    const SHOWN: usize = 8;
    let mut s = ids.iter().take(SHOWN).copied().collect::<Vec<_>>().join(", ");
    if ids.len() > SHOWN {
        s.push_str(&format!(", … ({} in all)", ids.len()));
    }
    s
}

/// A tensor's values as f64 (F32 widened), row-major.
fn values(t: &TensorView, name: &str, label: &str) -> Result<Vec<f64>> {
    let d = t.data();
    Ok(match t.dtype() {
        Dtype::F32 => {
            d.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64).collect()
        }
        Dtype::F64 => d.chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes"))).collect(),
        dt => bail!("{label}: tensor `{name}`: dtype {dt:?}, expected F32 or F64"),
    })
}

/// Check one trajectory (finite, rig(t0) frame) and return its poses. `what` names it in errors.
fn poses(v: &[f64], what: &dyn Fn() -> String) -> Result<Vec<Pose2>> {
    let mut out = Vec::with_capacity(v.len() / 3);
    let mut prev = Pose2::IDENTITY;
    for (i, p) in v.chunks_exact(3).enumerate() {
        for (c, name) in p.iter().zip(["x", "y", "yaw"]) {
            if !c.is_finite() {
                bail!("{}, step {}: non-finite {name} ({c})", what(), i + 1);
            }
        }
        let pose = Pose2::new(p[0], p[1], p[2]);
        let d = (pose.x - prev.x).hypot(pose.y - prev.y);
        if d > MAX_STEP_M {
            let from = if i == 0 { "the rig origin (t0)".to_string() } else { format!("step {i}") };
            bail!(
                "{}, step {}: ({:.2}, {:.2}) is {d:.1} m from {from}, more than {MAX_STEP_M} m in 0.1 s: \
                 poses must be in metres in the rig frame at t0, starting at t0+0.1 s",
                what(),
                i + 1,
                pose.x,
                pose.y
            );
        }
        out.push(pose);
        prev = pose;
    }
    Ok(out)
}

impl Predictions {
    /// Read and check a predictions file.
    pub fn read(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("reading predictions {}", path.display()))?;
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        Self::decode(&bytes, &path.display().to_string(), &stem)
    }

    /// Parse and check predictions bytes; `label` names the file in errors, `default_name` is
    /// the planner name when the metadata has none.
    pub fn decode(bytes: &[u8], label: &str, default_name: &str) -> Result<Self> {
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| anyhow::anyhow!("{label}: not a valid safetensors file: {e}"))?;
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| anyhow::anyhow!("{label}: {e}"))?;
        let meta = header.metadata().clone().unwrap_or_default();
        if let Some(f) = meta.get("frame") {
            if f != FRAME {
                bail!("{label}: metadata `frame` is `{f}`; trajectories must be in the rig frame at t0 (`{FRAME}`)");
            }
        }
        let ids_json = meta.get("clip_ids").with_context(|| {
            format!("{label}: no `clip_ids` metadata entry (a JSON list of the clips' ids, in the order of the tensors' first axis)")
        })?;
        let ids: Vec<String> = serde_json::from_str(ids_json)
            .with_context(|| format!("{label}: metadata `clip_ids` is not a JSON list of strings"))?;
        let mut seen = HashSet::new();
        if let Some(d) = ids.iter().find(|id| !seen.insert(id.as_str())) {
            bail!("{label}: clip id `{d}` appears twice in `clip_ids`");
        }
        if ids.iter().any(|id| id.is_empty()) {
            bail!("{label}: `clip_ids` holds an empty id");
        }
        for n in st.names() {
            if n != "trajectories" && n != "proposals" {
                bail!("{label}: unknown tensor `{n}` (a predictions file holds `trajectories` and optionally `proposals`)");
            }
        }
        let t = st.tensor("trajectories").map_err(|_| {
            anyhow::anyhow!("{label}: no tensor `trajectories` ([clips, samples, {FUT}, 3] x, y, yaw)")
        })?;
        let (c, s) = match t.shape() {
            &[c, s, FUT, 3] if c > 0 && s > 0 => (c, s),
            sh => bail!(
                "{label}: tensor `trajectories`: shape {sh:?}, expected [clips, samples, {FUT}, 3] \
                 (x, y, yaw at t0+0.1 … t0+6.4 s; clips, samples ≥ 1)"
            ),
        };
        if ids.len() != c {
            bail!("{label}: `clip_ids` has {} ids for the {c} clips of `trajectories`", ids.len());
        }
        let v = values(&t, "trajectories", label)?;
        let per_sample = FUT * 3;
        let mut trajectories = Vec::with_capacity(c);
        for (ci, id) in ids.iter().enumerate() {
            let mut clip = Vec::with_capacity(s);
            for si in 0..s {
                let off = (ci * s + si) * per_sample;
                let what = || format!("{label}: trajectories of clip {id}, sample {si}");
                clip.push(poses(&v[off..off + per_sample], &what)?);
            }
            trajectories.push(clip);
        }
        let proposals = match st.tensor("proposals") {
            Err(_) => Vec::new(),
            Ok(p) => {
                if p.dtype() != t.dtype() {
                    bail!(
                        "{label}: tensor `proposals`: dtype {:?}, `trajectories` is {:?}",
                        p.dtype(),
                        t.dtype()
                    );
                }
                let (b, l) = match p.shape() {
                    &[pc, ps, b, l, 3] if pc == c && ps == s && b > 0 && (1..=FUT).contains(&l) => (b, l),
                    sh => bail!(
                        "{label}: tensor `proposals`: shape {sh:?}, expected [{c}, {s}, branches, steps, 3] \
                         (the clips and samples of `trajectories`; branches ≥ 1, 1 ≤ steps ≤ {FUT})"
                    ),
                };
                let v = values(&p, "proposals", label)?;
                let mut all = Vec::with_capacity(c);
                for (ci, id) in ids.iter().enumerate() {
                    let mut clip = Vec::with_capacity(s);
                    for si in 0..s {
                        let mut branches = Vec::with_capacity(b);
                        for bi in 0..b {
                            let off = (((ci * s + si) * b) + bi) * l * 3;
                            let what =
                                || format!("{label}: proposals of clip {id}, sample {si}, branch {bi}");
                            branches.push(poses(&v[off..off + l * 3], &what)?);
                        }
                        clip.push(branches);
                    }
                    all.push(clip);
                }
                all
            }
        };
        let planner = meta.get("planner").cloned().unwrap_or_else(|| default_name.to_string());
        if planner.trim().is_empty() {
            bail!("{label}: metadata `planner` is empty (leave it out to use the file's name)");
        }
        Ok(Predictions { planner, ids, trajectories, proposals })
    }

    /// Samples per clip.
    pub fn samples(&self) -> usize {
        self.trajectories.first().map_or(0, Vec::len)
    }

    /// The file's bytes, values stored as `dtype` (F32 or F64).
    pub fn encode(&self, dtype: Dtype) -> Result<Vec<u8>> {
        let put = |out: &mut Vec<u8>, v: f64| match dtype {
            Dtype::F64 => out.extend(v.to_le_bytes()),
            _ => out.extend((v as f32).to_le_bytes()),
        };
        if !matches!(dtype, Dtype::F32 | Dtype::F64) {
            bail!("predictions are stored as F32 or F64, not {dtype:?}");
        }
        let (c, s) = (self.ids.len(), self.samples());
        if c == 0 || s == 0 || self.trajectories.len() != c {
            bail!("predictions: {} ids, {} clips of trajectories, {s} samples", c, self.trajectories.len());
        }
        let mut traj = Vec::new();
        for (clip, id) in self.trajectories.iter().zip(&self.ids) {
            if clip.len() != s || clip.iter().any(|t| t.len() != FUT) {
                let lens: Vec<usize> = clip.iter().map(Vec::len).collect();
                bail!("predictions: clip {id} has samples of {lens:?} poses; every clip needs {s} of {FUT}");
            }
            for p in clip.iter().flatten() {
                for v in [p.x, p.y, p.yaw] {
                    put(&mut traj, v);
                }
            }
        }
        let mut tensors = vec![("trajectories".to_string(), vec![c, s, FUT, 3], traj)];
        if !self.proposals.is_empty() {
            let b = self.proposals[0].first().map_or(0, Vec::len);
            let l = self.proposals[0].first().and_then(|x| x.first()).map_or(0, Vec::len);
            let mut prop = Vec::new();
            for (clip, id) in self.proposals.iter().zip(&self.ids) {
                if clip.len() != s || clip.iter().any(|bs| bs.len() != b || bs.iter().any(|p| p.len() != l)) {
                    bail!("predictions: clip {id}: proposals must be {s} samples × {b} branches × {l} poses, as the first clip's");
                }
                for p in clip.iter().flatten().flatten() {
                    for v in [p.x, p.y, p.yaw] {
                        put(&mut prop, v);
                    }
                }
            }
            if self.proposals.len() != c {
                bail!("predictions: proposals for {} of {c} clips", self.proposals.len());
            }
            tensors.push(("proposals".to_string(), vec![c, s, b, l, 3], prop));
        }
        let views: Vec<(String, TensorView)> = tensors
            .iter()
            .map(|(n, shape, d)| Ok((n.clone(), TensorView::new(dtype, shape.clone(), d)?)))
            .collect::<Result<_>>()?;
        let mut meta = HashMap::new();
        meta.insert("clip_ids".to_string(), serde_json::to_string(&self.ids)?);
        meta.insert("planner".to_string(), self.planner.clone());
        meta.insert("frame".to_string(), FRAME.to_string());
        Ok(safetensors::serialize(views, Some(meta))?)
    }

    /// Write the file atomically.
    pub fn write(&self, path: &Path, dtype: Dtype) -> Result<()> {
        let bytes = self.encode(dtype)?;
        if let Some(d) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
        }
        crate::fsutil::atomic_write(path, &bytes).with_context(|| format!("writing {}", path.display()))
    }

    /// The predictions in an `lcdrive eval --export` file, every number read exactly as written.
    /// `name` overrides the planner name the export records.
    pub fn from_export(path: &Path, name: Option<&str>) -> Result<Self> {
        let label = path.display().to_string();
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {label}"))?;
        let v: serde_json::Value =
            serde_json::from_str(&quote_numbers(&text)).with_context(|| format!("parsing {label}"))?;
        if v.get("format").and_then(|f| f.as_str()) != Some(super::export::FORMAT) {
            bail!("{label}: not an `lcdrive eval --export` file (format is not `{}`)", super::export::FORMAT);
        }
        /// Numbers arrive as their decimal text (see [`quote_numbers`]).
        #[derive(Deserialize)]
        struct ExportClip {
            id: String,
            samples: Vec<Vec<[String; 3]>>,
            #[serde(default)]
            proposals: Vec<Vec<Vec<[String; 3]>>>,
        }
        let clips: Vec<ExportClip> = serde_json::from_value(v.get("clips").cloned().unwrap_or_default())
            .with_context(|| format!("{label}: field `clips`"))?;
        if clips.is_empty() {
            bail!("{label}: no clips");
        }
        let num = |s: &str| s.parse::<f64>().with_context(|| format!("{label}: `{s}` is not a number"));
        let pose = |p: &[String; 3]| Ok(Pose2::new(num(&p[0])?, num(&p[1])?, num(&p[2])?));
        let to_poses = |t: &[[String; 3]]| t.iter().map(pose).collect::<Result<Vec<_>>>();
        let with_props = clips.iter().filter(|c| !c.proposals.is_empty()).count();
        if with_props != 0 && with_props != clips.len() {
            bail!("{label}: {with_props} of {} clips have proposals (all or none must)", clips.len());
        }
        let planner = match name {
            Some(n) => n.to_string(),
            None => match v.get("planner").and_then(|p| p.as_str()) {
                Some(p) => p.to_string(),
                None => path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default(),
            },
        };
        Ok(Predictions {
            planner,
            ids: clips.iter().map(|c| c.id.clone()).collect(),
            trajectories: clips
                .iter()
                .map(|c| c.samples.iter().map(|t| to_poses(t)).collect::<Result<_>>())
                .collect::<Result<_>>()?,
            proposals: clips
                .iter()
                .filter(|c| !c.proposals.is_empty())
                .map(|c| {
                    c.proposals
                        .iter()
                        .map(|s| s.iter().map(|b| to_poses(b)).collect::<Result<_>>())
                        .collect::<Result<_>>()
                })
                .collect::<Result<_>>()?,
        })
    }
}

/// JSON text with every number token quoted, so that its decimal text survives `serde_json`
/// (whose default float parsing may miss by one ulp) for `str::parse::<f64>` (correctly
/// rounded): the shortest round-trip numbers of an export then read back bit for bit.
fn quote_numbers(text: &str) -> String {
    let mut out = String::with_capacity(text.len() + text.len() / 4);
    let (mut in_str, mut escaped, mut in_num) = (false, false, false);
    for ch in text.chars() {
        if in_str {
            out.push(ch);
            if escaped {
                escaped = false;
            } else if ch == '\\' {
                escaped = true;
            } else if ch == '"' {
                in_str = false;
            }
            continue;
        }
        if in_num && !(ch.is_ascii_digit() || matches!(ch, '-' | '+' | '.' | 'e' | 'E')) {
            out.push('"');
            in_num = false;
        } else if !in_num && (ch.is_ascii_digit() || ch == '-') {
            out.push('"');
            in_num = true;
        }
        in_str = ch == '"';
        out.push(ch);
    }
    if in_num {
        out.push('"');
    }
    out
}

/// Where a `--planner file` row's trajectories came from (eval.json `predictions`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredictionsSource {
    pub file: PathBuf,
    pub sha256: String,
    /// The name in the file's metadata (the row is `file:NAME`).
    pub planner: String,
}

/// A predictions file as a [`Planner`]: each clip's stored samples, looked up by id.
pub struct FilePlanner {
    pub predictions: Predictions,
    pub source: PredictionsSource,
    by_id: HashMap<String, usize>,
}

impl FilePlanner {
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("reading predictions {}", path.display()))?;
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let predictions = Predictions::decode(&bytes, &path.display().to_string(), &stem)?;
        let by_id = predictions.ids.iter().enumerate().map(|(i, id)| (id.clone(), i)).collect();
        let source = PredictionsSource {
            file: std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf()),
            sha256: crate::fsutil::sha256_hex(&bytes),
            planner: predictions.planner.clone(),
        };
        Ok(FilePlanner { predictions, source, by_id })
    }

    pub fn samples(&self) -> usize {
        self.predictions.samples()
    }

    /// Every id of the file must be a clip of the split (`split_ids`, before `--limit` and
    /// `--shard`), and every evaluated clip must have predictions. `what` names the split.
    pub fn check_clips(&self, split_ids: &[&str], evaluated: &[Clip], what: &str) -> Result<()> {
        let file = self.source.file.display();
        let split: HashSet<&str> = split_ids.iter().copied().collect();
        let unknown: Vec<&str> =
            self.predictions.ids.iter().map(String::as_str).filter(|id| !split.contains(id)).collect();
        if !unknown.is_empty() {
            bail!("{file}: {} clip ids are not in {what}: {}", unknown.len(), shorten(&unknown));
        }
        let missing: Vec<&str> =
            evaluated.iter().map(|c| c.id.as_str()).filter(|id| !self.by_id.contains_key(*id)).collect();
        if !missing.is_empty() {
            bail!(
                "{file}: no predictions for {} of the {} clips evaluated from {what}: {}",
                missing.len(),
                evaluated.len(),
                shorten(&missing)
            );
        }
        Ok(())
    }
}

impl Planner for FilePlanner {
    fn name(&self) -> String {
        format!("{}:{}", super::planner::PlannerKind::File.name(), self.predictions.planner)
    }

    fn plan(&self, clip: &Clip, samples: usize, _: &mut Rng) -> Result<Plan> {
        let i = *self.by_id.get(&clip.id).with_context(|| {
            format!("{}: no predictions for clip {}", self.source.file.display(), clip.id)
        })?;
        let trajectories = self.predictions.trajectories[i].clone();
        if trajectories.len() != samples {
            bail!(
                "{}: {} samples, the evaluation asks for {samples}",
                self.source.file.display(),
                trajectories.len()
            );
        }
        let proposals = self.predictions.proposals.get(i).cloned().unwrap_or_default();
        let mut extras = serde_json::Map::new();
        extras.insert(
            "trajectories".into(),
            json!(trajectories.iter().map(|t| super::model::poses_json(t)).collect::<Vec<_>>()),
        );
        if !proposals.is_empty() {
            extras.insert(
                "proposals".into(),
                json!(proposals
                    .iter()
                    .map(|s| s.iter().map(|b| super::model::poses_json(b)).collect::<Vec<_>>())
                    .collect::<Vec<_>>()),
            );
        }
        Ok(Plan { trajectories, proposals, extras })
    }
}

/// `lcdrive predictions from-export`: convert, write, describe.
pub fn run_from_export(export: &Path, out: &Path, name: Option<&str>) -> Result<String> {
    let p = Predictions::from_export(export, name)?;
    // Check what was converted as the reader will (frame, finiteness) before writing it.
    let bytes = p.encode(Dtype::F64)?;
    Predictions::decode(&bytes, &export.display().to_string(), &p.planner)?;
    if let Some(d) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    crate::fsutil::atomic_write(out, &bytes).with_context(|| format!("writing {}", out.display()))?;
    let props = match p.proposals.first().and_then(|c| c.first()) {
        Some(b) => format!(", {} proposal branches of {} steps", b.len(), b.first().map_or(0, Vec::len)),
        None => String::new(),
    };
    Ok(format!(
        "wrote {} clips × {} samples{props} (planner `{}`) to {}\nscore them with: lcdrive eval … --planner file --predictions {}\n",
        p.ids.len(),
        p.samples(),
        p.planner,
        out.display(),
        out.display()
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{EgoBox, EvalConfig};
    use crate::data::fixtures::toy_clip;
    use crate::eval::evaluate::evaluate;
    use crate::eval::export::Export;
    use rand::Rng as _;

    /// Random samples around GT and two 20-step proposal branches per sample.
    struct Wobble;
    impl Planner for Wobble {
        fn name(&self) -> String {
            "wobble".into()
        }
        fn plan(&self, clip: &Clip, samples: usize, rng: &mut Rng) -> Result<Plan> {
            let gt = clip.future_poses();
            let mut noisy = |t: &[Pose2], a: f64| -> Vec<Pose2> {
                let (dx, dy) = (rng.random::<f64>() * a, rng.random::<f64>() * a - a / 2.0);
                t.iter()
                    .enumerate()
                    .map(|(i, p)| Pose2::new(p.x + dx * i as f64 / 64.0, p.y + dy, p.yaw))
                    .collect()
            };
            let trajectories: Vec<Vec<Pose2>> = (0..samples).map(|_| noisy(&gt, 3.0)).collect();
            let proposals = (0..samples).map(|_| (0..2).map(|_| noisy(&gt[..20], 1.0)).collect()).collect();
            Ok(Plan { trajectories, proposals, ..Default::default() })
        }
    }

    fn clips() -> Vec<Clip> {
        (0..5).map(|i| toy_clip(&format!("c{i}"), 3.0 + 2.0 * i as f32, 0.05 * i as f32, None)).collect()
    }

    fn preds() -> Predictions {
        let cs = clips();
        Predictions {
            planner: "mine".into(),
            ids: cs.iter().map(|c| c.id.clone()).collect(),
            trajectories: cs.iter().map(|c| vec![c.future_poses(); 2]).collect(),
            proposals: Vec::new(),
        }
    }

    fn err(bytes: &[u8]) -> String {
        format!("{:#}", Predictions::decode(bytes, "p.safetensors", "p").unwrap_err())
    }

    /// A safetensors file from raw parts (F32 values).
    fn raw(tensors: &[(&str, Vec<usize>, Vec<f32>)], meta: &[(&str, &str)]) -> Vec<u8> {
        let data: Vec<Vec<u8>> =
            tensors.iter().map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect()).collect();
        let views: Vec<(String, TensorView)> = tensors
            .iter()
            .zip(&data)
            .map(|((n, s, _), d)| (n.to_string(), TensorView::new(Dtype::F32, s.clone(), d).unwrap()))
            .collect();
        let meta = meta.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        safetensors::serialize(views, Some(meta)).unwrap()
    }

    fn straight(c: usize, s: usize) -> Vec<f32> {
        (0..c * s).flat_map(|_| (1..=FUT).flat_map(|i| [i as f32, 0.0, 0.0])).collect()
    }

    #[test]
    fn encode_decode_round_trip() {
        let mut p = preds();
        let f64s = Predictions::decode(&p.encode(Dtype::F64).unwrap(), "x", "x").unwrap();
        assert_eq!(f64s, p);
        p.proposals =
            p.trajectories.iter().map(|c| c.iter().map(|t| vec![t[..30].to_vec(); 3]).collect()).collect();
        let f32s = Predictions::decode(&p.encode(Dtype::F32).unwrap(), "x", "x").unwrap();
        assert_eq!((f32s.ids.clone(), f32s.samples(), f32s.proposals[4][1].len()), (p.ids.clone(), 2, 3));
        let d = f32s.trajectories[3][1][63].x - p.trajectories[3][1][63].x;
        assert!(d.abs() < 1e-5 && f32s.proposals[2][0][1].len() == 30, "{d}");
        // No `planner` entry: the default name; unknown metadata (safetensors.torch's) is ignored.
        let b = raw(
            &[("trajectories", vec![1, 1, FUT, 3], straight(1, 1))],
            &[("clip_ids", "[\"a\"]"), ("format", "pt")],
        );
        assert_eq!(Predictions::decode(&b, "f", "stem").unwrap().planner, "stem");
    }

    #[test]
    fn rejections_name_the_file_and_the_problem() {
        let t = |c, s| ("trajectories", vec![c, s, FUT, 3], straight(c, s));
        let ids = ("clip_ids", "[\"a\",\"b\"]");
        let m = err(&raw(&[t(2, 1)], &[]));
        assert!(m.contains("p.safetensors") && m.contains("no `clip_ids`"), "{m}");
        let m = err(&raw(&[t(3, 1)], &[ids]));
        assert!(m.contains("2 ids for the 3 clips"), "{m}");
        let m = err(&raw(&[t(2, 1)], &[("clip_ids", "[\"a\",\"a\"]")]));
        assert!(m.contains("`a` appears twice"), "{m}");
        let m = err(&raw(&[t(2, 1)], &[("clip_ids", "a, b")]));
        assert!(m.contains("not a JSON list"), "{m}");
        let m = err(&raw(&[("trajectories", vec![2, 1, 65, 3], vec![0.0; 2 * 65 * 3])], &[ids]));
        assert!(m.contains("shape [2, 1, 65, 3]") && m.contains("[clips, samples, 64, 3]"), "{m}");
        let m = err(&raw(&[("trajectory", vec![2, 1, FUT, 3], straight(2, 1))], &[ids]));
        assert!(m.contains("unknown tensor `trajectory`"), "{m}");
        let m = err(&raw(&[t(2, 1)], &[ids, ("frame", "map")]));
        assert!(m.contains("`frame` is `map`") && m.contains("rig_t0"), "{m}");
        let mut v = straight(2, 2);
        v[(3 * FUT + 9) * 3 + 1] = f32::NAN;
        let m = err(&raw(&[("trajectories", vec![2, 2, FUT, 3], v)], &[ids]));
        assert!(m.contains("clip b, sample 1, step 10: non-finite y"), "{m}");
        // Map coordinates: the first step is far from the rig origin.
        let v: Vec<f32> =
            straight(2, 1).iter().enumerate().map(|(i, x)| if i % 3 == 0 { x + 500.0 } else { *x }).collect();
        let m = err(&raw(&[("trajectories", vec![2, 1, FUT, 3], v)], &[ids]));
        assert!(m.contains("clip a, sample 0, step 1") && m.contains("rig frame at t0"), "{m}");
        let m = err(&raw(&[t(2, 1), ("proposals", vec![2, 2, 1, 10, 3], vec![0.0; 120])], &[ids]));
        assert!(m.contains("tensor `proposals`: shape [2, 2, 1, 10, 3]"), "{m}");
        let m = err(b"not safetensors");
        assert!(m.contains("p.safetensors: not a valid safetensors file"), "{m}");
    }

    #[test]
    fn ids_are_checked_against_the_split() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("p.safetensors");
        preds().write(&path, Dtype::F32).unwrap();
        let f = FilePlanner::load(&path).unwrap();
        assert_eq!(f.name(), "file:mine");
        let cs = clips();
        let split: Vec<&str> = cs.iter().map(|c| c.id.as_str()).chain(["c9"]).collect();
        f.check_clips(&split, &cs, "split `val`").unwrap();
        let m = f.check_clips(&split[1..], &cs[1..], "split `val`").unwrap_err().to_string();
        assert!(m.contains("p.safetensors") && m.contains("1 clip ids are not in split `val`: c0"), "{m}");
        let mut more = cs.clone();
        more.push(toy_clip("c9", 1.0, 0.0, None));
        let m = f.check_clips(&split, &more, "split `val`").unwrap_err().to_string();
        assert!(m.contains("no predictions for 1 of the 6 clips") && m.contains("c9"), "{m}");
    }

    #[test]
    fn export_round_trips_to_the_same_rows() {
        let (cs, ego) = (clips(), EgoBox::default());
        let cfg = EvalConfig { samples: 4, batch_size: 2, ..Default::default() };
        let mut ex = Export::default();
        let ev = evaluate(&cs, &Wobble, &ego, &cfg, 3, Some(&mut ex)).unwrap();
        let d = tempfile::tempdir().unwrap();
        let (json, st) = (d.path().join("export.json"), d.path().join("p.safetensors"));
        ex.write(&json, Some(&ev.overall)).unwrap();
        print!("{}", run_from_export(&json, &st, None).unwrap());
        let f = FilePlanner::load(&st).unwrap();
        assert_eq!((f.name().as_str(), f.samples()), ("file:wobble", 4));
        let again = evaluate(&cs, &f, &ego, &cfg, 0, None).unwrap();
        assert_eq!(again.overall, ev.overall);
        assert_eq!(again.reasoning, ev.reasoning);
        assert!(ev.reasoning.is_some());
        for (a, b) in ev.clips.iter().zip(&again.clips) {
            assert_eq!(
                (&a.id, a.ade, a.fde, a.min_ade, a.corner_dist),
                (&b.id, b.ade, b.fde, b.min_ade, b.corner_dist)
            );
            assert_eq!(
                (a.offroad_2_5, a.offroad_5_0, a.coll_2_5, a.coll_5_0),
                (b.offroad_2_5, b.offroad_5_0, b.coll_2_5, b.coll_5_0)
            );
            assert_eq!((&a.sample_ade, a.reasoning), (&b.sample_ade, b.reasoning));
        }
        // Numbers are read back bit for bit (serde_json alone may miss by one ulp).
        assert_eq!(
            quote_numbers(r#"{"a":[1.5,-2e-3,true,null],"s":"x\"1 2"}"#),
            r#"{"a":["1.5","-2e-3",true,null],"s":"x\"1 2"}"#
        );
    }
}
