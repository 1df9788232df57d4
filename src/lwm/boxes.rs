//! Decoding agents' boxes from the M LWM tokens alone: what the probe fits on frozen tokens, and
//! (beyond the paper, with `lwm.box_weight > 0`) an auxiliary pretraining objective that makes
//! the tokens keep where the nearest agents are.
//!
//! The paper's forecasting head reads every agent's own token, so nothing asks the two-token
//! bottleneck to carry the agents: the forecast can be right while the LWM tokens forget them.
use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::features::{Window, POS_SCALE, SIZE_SCALE, WINDOW};
use crate::config::LwmConfig;
use crate::nn::Linear;

/// Decoded per agent: x, y, sin ψ, cos ψ, length, width (the encoder's normalisation).
pub const BOX: usize = 6;

/// The loss's unit of position error (m): a 5 m miss weighs like a 1 m size error.
const POS_UNIT: f64 = 5.0;

/// MLP from the flattened LWM tokens `[B, M·d]` to the P nearest agents' boxes and existence.
pub struct BoxDecoder {
    fc1: Linear,
    fc2: Linear,
    boxes: Linear,
    exists: Linear,
    agents: usize,
}

impl BoxDecoder {
    pub fn new(cfg: &LwmConfig, vb: VarBuilder) -> Result<Self> {
        let (i, h, p) = (cfg.queries * cfg.d_lwm, cfg.d_lwm * cfg.ffn_mult, cfg.probe_agents);
        Ok(Self {
            fc1: Linear::kaiming(vb.pp("fc1"), i, h, true)?,
            fc2: Linear::kaiming(vb.pp("fc2"), h, h, true)?,
            boxes: Linear::kaiming(vb.pp("boxes"), h, p * BOX, true)?,
            exists: Linear::kaiming(vb.pp("exists"), h, p, true)?,
            agents: p,
        })
    }

    pub fn agents(&self) -> usize {
        self.agents
    }

    /// `lwm [B, M, d]` → boxes `[B, P, BOX]` and existence logits `[B, P]`.
    pub fn forward(&self, lwm: &Tensor) -> Result<(Tensor, Tensor)> {
        let b = lwm.dim(0)?;
        let h = self.fc2.forward(&self.fc1.forward(&lwm.flatten_from(1)?)?.relu()?)?.relu()?;
        Ok((self.boxes.forward(&h)?.reshape((b, self.agents, BOX))?, self.exists.forward(&h)?))
    }

    /// Per present slot: the position error in metres (over [`POS_UNIT`]), the squared error of
    /// (sin ψ, cos ψ) and the length/width error in metres, plus the existence BCE;
    /// `boxes [B, P, BOX]`, `present [B, P]` from [`targets`]. A squared error on the normalised
    /// row weighed a 90° heading error like 70 m of position, so positions were never learned;
    /// the corner distance alone, under position uncertainty, is least for a box shrunk to its
    /// centre, so heading and size were not learned either.
    pub fn loss(&self, lwm: &Tensor, boxes: &Tensor, present: &Tensor) -> Result<Tensor> {
        let (pb, logit) = self.forward(lwm)?;
        let err = (pb - boxes)?;
        let pos = err.narrow(D::Minus1, 0, 2)?.affine(POS_SCALE / POS_UNIT, 0.0)?.sqr()?.sum(D::Minus1)?;
        let pos = (pos + 1e-6)?.sqrt()?;
        let head = err.narrow(D::Minus1, 2, 2)?.sqr()?.sum(D::Minus1)?;
        let size = err.narrow(D::Minus1, 4, 2)?.abs()?.sum(D::Minus1)?.affine(SIZE_SCALE, 0.0)?;
        let per_slot = ((pos + head)? + size)?;
        let box_loss = (per_slot * present)?.sum_all()?.div(&present.sum_all()?.affine(1.0, 1.0)?)?;
        // Binary cross-entropy with logits, written with differentiable ops:
        // softplus(z) − y z = max(z, 0) + log(1 + e^{−|z|}) − y z.
        let bce = ((logit.relu()? + (logit.abs()?.neg()?.exp()? + 1.0)?.log()?)? - (&logit * present)?)?
            .mean_all()?;
        box_loss + bce
    }
}

/// Targets of a window: the P nearest slots' boxes at the window's reference (last) frame
/// (`[P, BOX]`) and their presence there (`[P]`).
pub fn targets(w: &Window, p: usize) -> (Vec<f32>, Vec<f32>) {
    let mut boxes = vec![0f32; p * BOX];
    let mut present = vec![0f32; p];
    for a in 0..p.min(w.n) {
        if w.step_valid[a * WINDOW + WINDOW - 1] > 0.0 {
            present[a] = 1.0;
            boxes[a * BOX..(a + 1) * BOX].copy_from_slice(&w.feat(a, WINDOW - 1)[..BOX]);
        }
    }
    (boxes, present)
}
