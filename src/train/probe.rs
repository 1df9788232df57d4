//! The probe (beyond the paper): the paper's stated limitation is that LWM tokens cannot be
//! turned back into something a person can look at. A small decoder from LWM_t (M × d) to the
//! boxes of the P nearest agents at the window's reference frame, trained on frozen tokens,
//! measures what the two tokens retain; its weights let `viz` draw what a token "sees".
use std::path::Path;

use anyhow::Result;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

use serde::{Deserialize, Serialize};

use super::optim::{AdamW, AdamWConfig, CosineSchedule};
use crate::config::LwmConfig;
use crate::data::loader::BatchSampler;
use crate::geometry::OrientedBox;
use crate::lwm::boxes::{targets, BoxDecoder, BOX};
use crate::lwm::features::{Window, WindowBatch, POS_SCALE, SIZE_SCALE};
use crate::lwm::forecast::ForecastSample;
use crate::lwm::LatentWorldModel;
use crate::nn::params::{save_params, seeded_varbuilder, sorted_params};

pub const WEIGHTS_FILE: &str = "probe.safetensors";

/// Val reconstruction errors of the probe and of a per-slot mean-box / majority baseline.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ProbeReport {
    pub agents: usize,
    pub steps: usize,
    /// Present (slot, window) pairs in val.
    pub val_present: usize,
    pub pos_err_m: f64,
    pub baseline_pos_err_m: f64,
    pub heading_err_deg: f64,
    pub baseline_heading_err_deg: f64,
    /// Mean absolute length/width error.
    pub size_err_m: f64,
    pub baseline_size_err_m: f64,
    /// Mean distance between decoded and true box corners (4 corners, matched in order, as the
    /// evaluator's Corner Dist): position, heading and size errors in one number of metres.
    pub corner_err_m: f64,
    pub baseline_corner_err_m: f64,
    /// The same corner error on the probe's own training windows: close to the val figure means
    /// the tokens lack the information (not that the probe overfits).
    pub train_corner_err_m: f64,
    pub existence_acc: f64,
    pub baseline_existence_acc: f64,
}

struct Data {
    tokens: Tensor,
    boxes: Vec<f32>,
    present: Vec<f32>,
}

fn encode_all(lwm: &LatentWorldModel, samples: &[ForecastSample], p: usize, dev: &Device) -> Result<Data> {
    let mut toks = Vec::new();
    let (mut boxes, mut present) = (Vec::new(), Vec::new());
    for chunk in samples.chunks(128) {
        let ws: Vec<&Window> = chunk.iter().map(|s| &s.window).collect();
        toks.push(lwm.encode(&WindowBatch::new(&ws, dev)?)?.detach());
        for s in chunk {
            let (b, e) = targets(&s.window, p);
            boxes.extend(b);
            present.extend(e);
        }
    }
    Ok(Data { tokens: Tensor::cat(&toks, 0)?, boxes, present })
}

/// A decoded `[x, y, sin ψ, cos ψ, l, w]` row in metres.
fn to_box(b: &[f32]) -> OrientedBox {
    OrientedBox {
        cx: b[0] as f64 * POS_SCALE,
        cy: b[1] as f64 * POS_SCALE,
        yaw: (b[2] as f64).atan2(b[3] as f64),
        length: b[4] as f64 * SIZE_SCALE,
        width: b[5] as f64 * SIZE_SCALE,
    }
}

/// Over present slots: count, mean position / heading / size / corner error, and existence
/// accuracy over all slots.
struct Errors {
    n: usize,
    pos: f64,
    head: f64,
    size: f64,
    corner: f64,
    acc: f64,
}

fn errors(pb: &[f32], logit: &[f32], boxes: &[f32], present: &[f32]) -> Errors {
    let (mut n, mut pos, mut head, mut size, mut corner, mut correct) = (0usize, 0.0, 0.0, 0.0, 0.0, 0usize);
    for (i, &e) in present.iter().enumerate() {
        if (logit[i] > 0.0) == (e > 0.0) {
            correct += 1;
        }
        if e == 0.0 {
            continue;
        }
        let (p, t) = (&pb[i * BOX..(i + 1) * BOX], &boxes[i * BOX..(i + 1) * BOX]);
        n += 1;
        pos += f64::hypot((p[0] - t[0]) as f64, (p[1] - t[1]) as f64) * POS_SCALE;
        let dy = (p[2] as f64).atan2(p[3] as f64) - (t[2] as f64).atan2(t[3] as f64);
        head += crate::geometry::wrap_angle(dy).abs().to_degrees();
        size += ((p[4] - t[4]).abs() + (p[5] - t[5]).abs()) as f64 / 2.0 * SIZE_SCALE;
        let (cp, ct) = (to_box(p).corners(), to_box(t).corners());
        corner += cp.iter().zip(&ct).map(|(a, b)| (a.0 - b.0).hypot(a.1 - b.1)).sum::<f64>() / 4.0;
    }
    let d = |a: f64| if n == 0 { 0.0 } else { a / n as f64 };
    Errors {
        n,
        pos: d(pos),
        head: d(head),
        size: d(size),
        corner: d(corner),
        acc: correct as f64 / present.len().max(1) as f64,
    }
}

/// Train the probe on frozen LWM tokens of `train`, report on `val`, save it to `out`.
pub fn fit(
    lwm: &LatentWorldModel,
    train: &[ForecastSample],
    val: &[ForecastSample],
    cfg: &LwmConfig,
    seed: u64,
    out: &Path,
    dev: &Device,
) -> Result<ProbeReport> {
    let p = cfg.probe_agents;
    let tr = encode_all(lwm, train, p, dev)?;
    let va = encode_all(lwm, val, p, dev)?;
    let varmap = VarMap::new();
    let probe = BoxDecoder::new(
        cfg,
        seeded_varbuilder(&varmap, crate::rng::derive_seed(seed, "lwm-probe", 0), dev).pp("probe"),
    )?;
    let params = sorted_params(&varmap);
    let mut opt = AdamW::new(params.clone(), AdamWConfig::default())?;
    let sched = CosineSchedule {
        base_lr: cfg.probe_lr,
        min_lr: cfg.probe_lr * 0.05,
        warmup: 50.min(cfg.probe_steps as u64 / 10),
        total: cfg.probe_steps as u64,
    };
    let s = train.len();
    let boxes_t = Tensor::from_vec(tr.boxes.clone(), (s, p, BOX), dev)?;
    let present_t = Tensor::from_vec(tr.present.clone(), (s, p), dev)?;
    let mut sampler = BatchSampler::new(s, 256.min(s), crate::rng::derive_seed(seed, "lwm-probe-batches", 0));
    for step in 0..cfg.probe_steps as u64 {
        let idx = Tensor::from_vec(
            sampler.next_batch().iter().map(|&i| i as u32).collect::<Vec<_>>(),
            (256.min(s),),
            dev,
        )?;
        let l = probe.loss(
            &tr.tokens.index_select(&idx, 0)?,
            &boxes_t.index_select(&idx, 0)?,
            &present_t.index_select(&idx, 0)?,
        )?;
        opt.clip_and_step(&l.backward()?, sched.lr(step), Some(1.0))?;
    }
    let (pb, logit) = probe.forward(&va.tokens)?;
    let pb: Vec<f32> = pb.flatten_all()?.to_vec1()?;
    let logit: Vec<f32> = logit.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let e = errors(&pb, &logit, &va.boxes, &va.present);
    let (tpb, tlogit) = probe.forward(&tr.tokens)?;
    let (tpb, tlogit): (Vec<f32>, Vec<f32>) =
        (tpb.flatten_all()?.to_vec1()?, tlogit.flatten_all()?.to_vec1()?);
    let train_e = errors(&tpb, &tlogit, &tr.boxes, &tr.present);
    // Baseline: each slot's mean train box (heading via the mean sin/cos) and majority presence.
    let mut mean = vec![0f64; p * BOX];
    let mut cnt = vec![0f64; p];
    for i in 0..s * p {
        if tr.present[i] > 0.0 {
            cnt[i % p] += 1.0;
            for k in 0..BOX {
                mean[(i % p) * BOX + k] += tr.boxes[i * BOX + k] as f64;
            }
        }
    }
    let vn = val.len();
    let base_b: Vec<f32> = (0..vn * p)
        .flat_map(|i| (0..BOX).map(move |k| (i, k)))
        .map(|(i, k)| (mean[(i % p) * BOX + k] / cnt[i % p].max(1.0)) as f32)
        .collect();
    let base_l: Vec<f32> =
        (0..vn * p).map(|i| if cnt[i % p] * 2.0 > s as f64 { 1.0 } else { -1.0 }).collect();
    let b = errors(&base_b, &base_l, &va.boxes, &va.present);
    let meta = std::collections::HashMap::from([("agents".to_string(), p.to_string())]);
    save_params(&out.join(WEIGHTS_FILE), &params, &meta)?;
    Ok(ProbeReport {
        agents: p,
        steps: cfg.probe_steps,
        val_present: e.n,
        pos_err_m: e.pos,
        baseline_pos_err_m: b.pos,
        heading_err_deg: e.head,
        baseline_heading_err_deg: b.head,
        size_err_m: e.size,
        baseline_size_err_m: b.size,
        corner_err_m: e.corner,
        baseline_corner_err_m: b.corner,
        train_corner_err_m: train_e.corner,
        existence_acc: e.acc,
        baseline_existence_acc: b.acc,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Normalised row of a box at (x, y) m with heading ψ and size l × w m.
    fn row(x: f64, y: f64, yaw: f64, l: f64, w: f64) -> Vec<f32> {
        [x / POS_SCALE, y / POS_SCALE, yaw.sin(), yaw.cos(), l / SIZE_SCALE, w / SIZE_SCALE]
            .map(|v| v as f32)
            .to_vec()
    }

    #[test]
    fn errors_by_hand() {
        let t = [row(10.0, 5.0, 0.0, 4.0, 2.0), row(0.0, 0.0, 0.0, 4.0, 2.0), row(0.0, 0.0, 0.0, 1.0, 1.0)]
            .concat();
        // Slot 0: shifted 3 m, 4 m → every corner 5 m off. Slot 1: turned by π → each corner
        // lands on the opposite one, 2·√(2² + 1²) m away. Slot 2: absent, predicted absent.
        let p = [
            row(13.0, 9.0, 0.0, 4.0, 2.0),
            row(0.0, 0.0, std::f64::consts::PI, 4.0, 2.0),
            row(0.0, 0.0, 0.0, 9.0, 9.0),
        ]
        .concat();
        let e = errors(&p, &[1.0, -1.0, -1.0], &t, &[1.0, 1.0, 0.0]);
        assert_eq!(e.n, 2);
        assert!((e.pos - 2.5).abs() < 1e-5, "{}", e.pos);
        assert!((e.head - 90.0).abs() < 1e-3, "{}", e.head);
        assert!(e.size.abs() < 1e-5);
        assert!((e.corner - (5.0 + 2.0 * 5f64.sqrt()) / 2.0).abs() < 1e-4, "{}", e.corner);
        assert!((e.acc - 2.0 / 3.0).abs() < 1e-12);
    }
}
