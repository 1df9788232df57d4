//! The trajectory codebook (paper §3.1 "Trajectory Tokenizer"): `k` motion primitives, each an
//! ego-frame Δ-pose (Δx, Δy, Δψ) over one 0.1 s step, fitted by k-means on the training split.
//!
//! - Code 0 is the explicit zero-motion code (standing still), fixed during fitting (as CAT-K does).
//! - Distances weigh Δψ by `yaw_scale` metres per radian, in fitting and in encoding alike.
//! - [`Codebook::encode`] is closed-loop: each step's code is the one whose integration from the
//!   previously *decoded* pose lands nearest the GT pose, so quantisation error does not accumulate.
//! - [`Codebook::decode`] integrates codes from the start pose by SE(2) composition.
pub mod kmeans;
pub mod recon;

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::config::{CodebookConfig, Config};
use crate::data::Clip;
use crate::geometry::{self, wrap_angle, Pose2};

pub use recon::ReconReport;

pub const FORMAT_VERSION: u32 = 1;
/// The zero-motion code.
pub const ZERO_CODE: u32 = 0;

/// What the file records about how the codebook was made.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CodebookMeta {
    pub format_version: u32,
    pub k: usize,
    pub yaw_scale: f64,
    pub zero_code: u32,
    /// sha256 of the clustered Δ-poses (little-endian f64 x, y, ψ per point).
    pub data_hash: String,
    pub points: usize,
    pub iterations: usize,
    pub converged: bool,
    /// k-means objective in the scaled space (m²).
    pub inertia: f64,
    /// Training points per code (0 = dead code).
    pub counts: Vec<usize>,
    pub seed: u64,
    pub config: CodebookConfig,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Codebook {
    /// The `k` Δ-poses; `deltas[0]` is the identity.
    pub deltas: Vec<Pose2>,
    pub meta: CodebookMeta,
}

/// Every training Δ-pose (64 per clip, from the t0 pose) as `[Δx, Δy, Δψ]`, unscaled.
pub fn training_deltas(clips: &[Clip]) -> Vec<[f64; 3]> {
    clips
        .iter()
        .flat_map(|c| geometry::deltas(&Pose2::IDENTITY, &c.future_poses()))
        .map(|d| [d.x, d.y, d.yaw])
        .collect()
}

fn hash_points(points: &[[f64; 3]]) -> String {
    let bytes: Vec<u8> = points.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    crate::fsutil::sha256_hex(&bytes)
}

/// Integrate `codes` from `start` with a codebook's Δ-poses `deltas`. Errors on a code outside
/// the vocabulary.
pub fn decode_with(deltas: &[Pose2], start: &Pose2, codes: &[u32]) -> Result<Vec<Pose2>> {
    let ds = codes
        .iter()
        .enumerate()
        .map(|(i, &c)| {
            deltas.get(c as usize).copied().with_context(|| {
                format!("decode: code {c} at step {i} is outside the codebook (k = {})", deltas.len())
            })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(geometry::integrate(start, &ds))
}

impl Codebook {
    /// Fit on unscaled Δ-poses `[Δx, Δy, Δψ]`.
    pub fn fit(deltas: &[[f64; 3]], cfg: &CodebookConfig, seed: u64) -> Result<Codebook> {
        if deltas.is_empty() {
            bail!("codebook fit: no training Δ-poses");
        }
        if let Some(i) = deltas.iter().position(|d| d.iter().any(|v| !v.is_finite())) {
            bail!("codebook fit: Δ-pose {i} is not finite");
        }
        let s = cfg.yaw_scale;
        let scaled: Vec<[f64; 3]> = deltas.iter().map(|d| [d[0], d[1], d[2] * s]).collect();
        let params =
            kmeans::KMeansParams { k: cfg.k, max_iters: cfg.max_iters, tol: cfg.tol, fixed: vec![[0.0; 3]] };
        let r = kmeans::fit(&scaled, &params, &mut crate::rng::rng_for(seed, "codebook", 0));
        let codes = r.centres.iter().map(|c| Pose2::new(c[0], c[1], c[2] / s)).collect();
        let meta = CodebookMeta {
            format_version: FORMAT_VERSION,
            k: cfg.k,
            yaw_scale: s,
            zero_code: ZERO_CODE,
            data_hash: hash_points(deltas),
            points: deltas.len(),
            iterations: r.iterations,
            converged: r.converged,
            inertia: r.inertia,
            counts: r.counts,
            seed,
            config: cfg.clone(),
        };
        Ok(Codebook { deltas: codes, meta })
    }

    pub fn k(&self) -> usize {
        self.deltas.len()
    }

    /// Nearest code to a desired Δ-pose under the scaled metric (lowest index on ties).
    pub fn nearest(&self, d: &Pose2) -> u32 {
        let s2 = self.meta.yaw_scale * self.meta.yaw_scale;
        let mut best = (f64::INFINITY, 0u32);
        for (j, c) in self.deltas.iter().enumerate() {
            let dz = c.yaw - d.yaw;
            // Per-step yaws are small; wrap only when needed (fmod is slow in this hot loop).
            let dz = if dz.abs() > std::f64::consts::PI { wrap_angle(dz) } else { dz };
            let (dx, dy) = (c.x - d.x, c.y - d.y);
            let dist = dx * dx + dy * dy + s2 * dz * dz;
            if dist < best.0 {
                best = (dist, j as u32);
            }
        }
        best.1
    }

    /// Closed-loop tokenisation of `poses` starting at `start`. Composing code c onto the decoded
    /// pose q lands at q∘c; its distance to the target p equals the distance between c and
    /// q⁻¹∘p (rotation preserves lengths), so each step is a nearest-code search on q⁻¹∘p.
    pub fn encode(&self, start: &Pose2, poses: &[Pose2]) -> Vec<u32> {
        let mut cur = *start;
        poses
            .iter()
            .map(|p| {
                let c = self.nearest(&cur.delta_to(p));
                cur = cur.compose(&self.deltas[c as usize]);
                c
            })
            .collect()
    }

    /// Integrate codes from `start`. Errors on a code outside the vocabulary.
    pub fn decode(&self, start: &Pose2, codes: &[u32]) -> Result<Vec<Pose2>> {
        decode_with(&self.deltas, start, codes)
    }

    /// Safetensors: tensor `deltas` (F64, [k, 3]) and metadata entry `lcdrive` (JSON meta).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let data: Vec<u8> =
            self.deltas.iter().flat_map(|d| [d.x, d.y, d.yaw]).flat_map(|v| v.to_le_bytes()).collect();
        let view = TensorView::new(Dtype::F64, vec![self.k(), 3], &data)?;
        let mut info = HashMap::new();
        info.insert("lcdrive".to_string(), serde_json::to_string(&self.meta)?);
        Ok(safetensors::serialize([("deltas".to_string(), view)], Some(info))?)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        crate::fsutil::atomic_write(path, &self.to_bytes()?)
    }

    pub fn load(path: &Path) -> Result<Codebook> {
        let bytes = std::fs::read(path).with_context(|| format!("reading codebook {}", path.display()))?;
        Self::from_bytes(&bytes).with_context(|| format!("codebook {}", path.display()))
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<Codebook> {
        let (_, header) = SafeTensors::read_metadata(bytes).context("not a safetensors file")?;
        let meta_json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("lcdrive"))
            .context("metadata entry `lcdrive` missing")?;
        let meta: CodebookMeta = serde_json::from_str(meta_json).context("metadata entry `lcdrive`")?;
        if meta.format_version != FORMAT_VERSION {
            bail!("format_version {} (this build reads {FORMAT_VERSION})", meta.format_version);
        }
        let st = SafeTensors::deserialize(bytes).context("not a safetensors file")?;
        let t = st.tensor("deltas").context("tensor `deltas` missing")?;
        if t.dtype() != Dtype::F64 || t.shape() != [meta.k, 3] {
            bail!("tensor `deltas`: expected F64 [{}, 3], found {:?} {:?}", meta.k, t.dtype(), t.shape());
        }
        let vals: Vec<f64> =
            t.data().chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes"))).collect();
        if let Some(i) = vals.iter().position(|v| !v.is_finite()) {
            bail!("tensor `deltas`: non-finite value at code {}", i / 3);
        }
        if !(meta.yaw_scale.is_finite() && meta.yaw_scale > 0.0) {
            bail!("metadata `yaw_scale`: {} is not > 0", meta.yaw_scale);
        }
        if meta.counts.len() != meta.k {
            bail!("metadata `counts`: {} entries for k = {}", meta.counts.len(), meta.k);
        }
        let deltas: Vec<Pose2> = vals.chunks_exact(3).map(|v| Pose2::new(v[0], v[1], v[2])).collect();
        if deltas[meta.zero_code as usize] != Pose2::IDENTITY {
            bail!("code {} should be the zero-motion code, found {:?}", meta.zero_code, deltas[0]);
        }
        Ok(Codebook { deltas, meta })
    }
}

/// A float64 `.npy` array of `rows × 3` (for `scripts/kmeans_ref.py`).
pub fn npy_bytes(rows: &[[f64; 3]]) -> Vec<u8> {
    let mut header = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': ({}, 3), }}", rows.len());
    // Magic (6) + version (2) + header length (2) + header, padded with spaces to 64 bytes, '\n'.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((header.len() as u16).to_le_bytes());
    out.extend(header.as_bytes());
    out.extend(rows.iter().flatten().flat_map(|v| v.to_le_bytes()));
    out
}

/// `lcdrive codebook fit`: fit on the train split, save, and report the reconstruction floor on
/// val (or train when there is no val split). `export_points` writes the scaled Δ-poses that
/// were clustered as `.npy`, for the scikit-learn comparison.
pub fn run_fit(cfg: &Config, data: &Path, out: &Path, export_points: Option<&Path>) -> Result<String> {
    let ds = crate::data::Dataset::open_with(data, &cfg.data.limits)?;
    let train = ds.load_split("train")?;
    let deltas = training_deltas(&train);
    if let Some(p) = export_points {
        let s = cfg.codebook.yaw_scale;
        let scaled: Vec<[f64; 3]> = deltas.iter().map(|d| [d[0], d[1], d[2] * s]).collect();
        crate::fsutil::atomic_write(p, &npy_bytes(&scaled))?;
    }
    let t = std::time::Instant::now();
    let cb = Codebook::fit(&deltas, &cfg.codebook, cfg.seed)?;
    let secs = t.elapsed().as_secs_f64();
    cb.save(out)?;
    let (split, clips) = if ds.manifest.splits.contains_key("val") {
        ("val", ds.load_split("val")?)
    } else {
        ("train", train)
    };
    let rep = ReconReport::compute(&cb, &clips);
    let m = &cb.meta;
    Ok(format!(
        "codebook k={} yaw_scale={} m/rad fitted on {} Δ-poses from {} train clips in {secs:.2} s \
         ({} Lloyd iterations, {}converged, inertia {:.6e})\nsplit {split}: {rep}\nwrote {}\n",
        m.k,
        m.yaw_scale,
        m.points,
        m.points / crate::data::clip::FUT,
        m.iterations,
        if m.converged { "" } else { "not " },
        m.inertia,
        out.display()
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::fixtures::toy_clip;

    pub(crate) fn toy_clips() -> Vec<Clip> {
        let mut v = Vec::new();
        for (i, speed) in [0.0f32, 2.0, 5.0, 8.0, 12.0, 15.0].iter().enumerate() {
            for (j, yr) in [-0.2f32, -0.05, 0.0, 0.05, 0.2].iter().enumerate() {
                v.push(toy_clip(&format!("c{i}_{j}"), *speed, *yr, None));
            }
        }
        v
    }

    fn small_cfg(k: usize) -> CodebookConfig {
        CodebookConfig { k, yaw_scale: 5.0, max_iters: 50, tol: 0.0 }
    }

    #[test]
    fn zero_code_and_exact_round_trip_of_codes() {
        let clips = toy_clips();
        let cb = Codebook::fit(&training_deltas(&clips), &small_cfg(40), 3).unwrap();
        assert_eq!(cb.deltas[0], Pose2::IDENTITY);
        // Decoding a code sequence then encoding it again gives the same codes (every step is
        // exactly reachable from the decoded pose).
        let codes: Vec<u32> = (0..64).map(|i| (i * 7 % 40) as u32).collect();
        let poses = cb.decode(&Pose2::IDENTITY, &codes).unwrap();
        let back = cb.encode(&Pose2::IDENTITY, &poses);
        let again = cb.decode(&Pose2::IDENTITY, &back).unwrap();
        for (a, b) in poses.iter().zip(&again) {
            assert!((a.x - b.x).abs() < 1e-9 && (a.y - b.y).abs() < 1e-9, "{a:?} vs {b:?}");
        }
        assert!(cb.decode(&Pose2::IDENTITY, &[40]).unwrap_err().to_string().contains("code 40"));
    }

    #[test]
    fn closed_loop_beats_open_loop() {
        let clips = toy_clips();
        let cb = Codebook::fit(&training_deltas(&clips), &small_cfg(24), 1).unwrap();
        // Open loop: nearest code to each GT Δ-pose independently, error accumulates.
        let (mut closed, mut open) = (0.0, 0.0);
        for c in &clips {
            let gt = c.future_poses();
            let cl = cb.decode(&Pose2::IDENTITY, &cb.encode(&Pose2::IDENTITY, &gt)).unwrap();
            let ol_codes: Vec<u32> =
                geometry::deltas(&Pose2::IDENTITY, &gt).iter().map(|d| cb.nearest(d)).collect();
            let ol = cb.decode(&Pose2::IDENTITY, &ol_codes).unwrap();
            closed += (cl[63].x - gt[63].x).hypot(cl[63].y - gt[63].y);
            open += (ol[63].x - gt[63].x).hypot(ol[63].y - gt[63].y);
        }
        assert!(closed < 0.5 * open, "closed-loop FDE sum {closed} vs open-loop {open}");
        // A standing clip is encoded entirely with the zero code.
        let still = cb.encode(&Pose2::IDENTITY, &clips[2].future_poses());
        assert!(still.iter().all(|&c| c == ZERO_CODE), "{still:?}");
    }

    #[test]
    fn save_load_round_trip_and_rejects_tampering() {
        let clips = toy_clips();
        let cb = Codebook::fit(&training_deltas(&clips), &small_cfg(16), 0).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("cb.safetensors");
        cb.save(&p).unwrap();
        let back = Codebook::load(&p).unwrap();
        assert_eq!(back, cb);
        assert_eq!(back.meta.data_hash.len(), 64);
        // Same seed and data ⇒ the same bytes.
        let again = Codebook::fit(&training_deltas(&clips), &small_cfg(16), 0).unwrap();
        assert_eq!(again.to_bytes().unwrap(), cb.to_bytes().unwrap());
        std::fs::write(&p, b"garbage").unwrap();
        let msg = format!("{:#}", Codebook::load(&p).unwrap_err());
        assert!(msg.contains("cb.safetensors"), "{msg}");
        let mut bad = cb.clone();
        bad.deltas[0].x = 1.0;
        let msg = format!("{:#}", Codebook::from_bytes(&bad.to_bytes().unwrap()).unwrap_err());
        assert!(msg.contains("zero-motion"), "{msg}");
    }
}
