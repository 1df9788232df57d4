//! The per-agent temporal encoder (paper App. A.1): each agent's 10-frame window becomes one
//! token. Agents are encoded independently; cross-agent aggregation is the [`super::Compressor`].
use candle_core::{Module, Result, Tensor};
use candle_nn::{Embedding, VarBuilder};

use super::features::{WindowBatch, FEATS, WINDOW};
use super::layers::{CrossAttention, Mlp, Norm, EMB_INIT};
use crate::config::LwmConfig;
use crate::data::AgentClass;
use crate::nn::{broadcast_add, Linear};

pub struct AgentEncoder {
    input: Linear,
    /// Learned timestep embedding `[WINDOW, d]`, added along the temporal axis.
    time: Tensor,
    /// Agent-type embedding, shared over timesteps.
    agent_type: Embedding,
    blocks: Vec<Mlp>,
    /// Temporal pooling: one learned query attends over the agent's valid timesteps.
    pool_query: Tensor,
    pool_norm: Norm,
    pool: CrossAttention,
    out_norm: Norm,
    d: usize,
}

impl AgentEncoder {
    pub fn new(cfg: &LwmConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.d_lwm;
        Ok(Self {
            input: Linear::kaiming(vb.pp("input"), FEATS, d, true)?,
            time: vb.get_with_hints((WINDOW, d), "time_emb", EMB_INIT)?,
            agent_type: Embedding::new(vb.get_with_hints((AgentClass::COUNT, d), "type_emb", EMB_INIT)?, d),
            blocks: (0..cfg.mlp_blocks)
                .map(|i| Mlp::new(d, d * cfg.ffn_mult, vb.pp(format!("blocks.{i}"))))
                .collect::<Result<_>>()?,
            pool_query: vb.get_with_hints((1, 1, d), "pool_query", EMB_INIT)?,
            pool_norm: Norm::new(d, vb.pp("pool_norm"))?,
            pool: CrossAttention::new(d, cfg.heads, vb.pp("pool"))?,
            out_norm: Norm::new(d, vb.pp("out_norm"))?,
            d,
        })
    }

    /// Agent tokens `[B, S, d]` (S = the batch's agent slots); padding agents come out exactly zero.
    /// Only the present agents are computed (every op before the pooling is per agent and
    /// timestep, the pooling per agent), then placed in their slots.
    pub fn forward(&self, w: &WindowBatch) -> Result<Tensor> {
        let (b, s, d) = (w.len(), w.slots(), self.d);
        let p = w.present();
        if p == 0 {
            return Tensor::zeros((b, s, d), self.time.dtype(), self.time.device());
        }
        let typ = self.agent_type.forward(&w.class)?.unsqueeze(1)?;
        let mut x = broadcast_add(&broadcast_add(&self.input.forward(&w.feats)?, &self.time)?, &typ)?;
        for blk in &self.blocks {
            x = (&x + blk.forward(&x)?)?;
        }
        let kv = self.pool_norm.forward(&x)?;
        let q = self.pool_query.broadcast_as((p, 1, d))?.contiguous()?;
        let pooled = self.pool.forward(&q, &kv, &w.step_valid)?.reshape((p, d))?;
        let zero = Tensor::zeros((1, d), pooled.dtype(), pooled.device())?;
        Tensor::cat(&[&self.out_norm.forward(&pooled)?, &zero], 0)?
            .index_select(&w.slot_rows, 0)?
            .reshape((b, s, d))
    }
}
