//! The two-token compressor (paper App. A.1): M learned queries attend to the N agent tokens
//! through one pre-norm cross-attention + feed-forward layer applied `compressor_layers` times
//! with the SAME parameters; learned positional embeddings on agent slots and queries.
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::layers::{CrossAttention, Mlp, Norm, EMB_INIT};
use crate::config::LwmConfig;
use crate::nn::broadcast_add;

/// The one layer whose weights every application shares.
struct CompressorLayer {
    norm_q: Norm,
    norm_kv: Norm,
    attn: CrossAttention,
    ffn: Mlp,
}

pub struct Compressor {
    queries: Tensor,
    query_pos: Tensor,
    agent_pos: Tensor,
    layer: CompressorLayer,
    layers: usize,
    out_norm: Norm,
}

impl Compressor {
    pub fn new(cfg: &LwmConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.d_lwm;
        let lv = vb.pp("layer");
        Ok(Self {
            queries: vb.get_with_hints((cfg.queries, d), "queries", EMB_INIT)?,
            query_pos: vb.get_with_hints((cfg.queries, d), "query_pos", EMB_INIT)?,
            agent_pos: vb.get_with_hints((cfg.agents, d), "agent_pos", EMB_INIT)?,
            layer: CompressorLayer {
                norm_q: Norm::new(d, lv.pp("norm_q"))?,
                norm_kv: Norm::new(d, lv.pp("norm_kv"))?,
                attn: CrossAttention::new(d, cfg.heads, lv.pp("attn"))?,
                ffn: Mlp::new(d, d * cfg.ffn_mult, lv.pp("ffn"))?,
            },
            layers: cfg.compressor_layers,
            out_norm: Norm::new(d, vb.pp("out_norm"))?,
        })
    }

    /// `agents [B, S, d]`, `agent_valid [B, S]` (S ≤ N slots, nearest first) → LWM tokens
    /// `[B, M, d]`.
    pub fn forward(&self, agents: &Tensor, agent_valid: &Tensor) -> Result<Tensor> {
        let (b, s, _) = agents.dims3()?;
        let n = self.agent_pos.dim(0)?;
        if s > n {
            candle_core::bail!("Compressor: {s} agent slots, configured for at most {n}");
        }
        let agent_pos = self.agent_pos.narrow(0, 0, s)?;
        let (m, d) = self.queries.dims2()?;
        let l = &self.layer;
        // Agent tokens are not updated across layers, so their keys/values are computed once.
        // Padding slots become exact zeros (positional embedding included) before projection.
        let kv = broadcast_add(&l.norm_kv.forward(agents)?, &agent_pos)?
            .broadcast_mul(&agent_valid.unsqueeze(2)?)?;
        let mut x = self.queries.broadcast_as((b, m, d))?.contiguous()?;
        for _ in 0..self.layers {
            let q = broadcast_add(&l.norm_q.forward(&x)?, &self.query_pos)?;
            x = (&x + l.attn.forward(&q, &kv, agent_valid)?)?;
            x = (&x + l.ffn.forward(&x)?)?;
        }
        self.out_norm.forward(&x)
    }
}
