//! Action-conditioned LWM targets (paper App. A.2): for proposal block A_t (10 Δ-poses covering
//! future steps 10t+1 … 10t+10), start from the GT ego pose at the start of the window, integrate
//! the block, and at each of its 10 steps re-centre the GT agent boxes into the integrated ego
//! pose; the encoder turns that window into the target LWM_{t+1}.
//!
//! With `lwm.target_anchor = "proposal"` a block starts where the proposal's own earlier blocks
//! put the ego instead, so the targets carry the proposal's drift (a collision, a stall).
//!
//! Takes Δ-poses, not code ids, so it does not depend on the codebook: callers decode first.
use anyhow::{bail, Result};
use candle_core::{Device, Tensor};
use rayon::prelude::*;

use super::features::{build_window, gt_ego_pose, Window, WindowBatch, WINDOW};
use super::LatentWorldModel;
use crate::config::TargetAnchor;
use crate::data::clip::{Clip, FUT, T0};
use crate::geometry::{integrate, Pose2};

/// 1.0 s blocks that fit in the 6.4 s future.
pub const MAX_BLOCKS: usize = FUT / WINDOW;

/// One target to build: block `block` (0-based: A_0 covers t0+0.1 … t0+1.0 s) of `clip`, driven
/// by the block's 10 Δ-poses, starting at the GT ego pose (`earlier: None`) or where the
/// proposal's earlier blocks, `earlier` (their 10·block Δ-poses), lead from t0.
#[derive(Debug, Clone, Copy)]
pub struct BlockRequest<'a> {
    pub clip: &'a Clip,
    pub block: usize,
    pub deltas: &'a [Pose2],
    pub earlier: Option<&'a [Pose2]>,
}

impl<'a> BlockRequest<'a> {
    /// Block `block` of a proposal whose codes' Δ-poses are `all` (at least 10·(block + 1)),
    /// anchored as `anchor` says.
    pub fn of_proposal(clip: &'a Clip, block: usize, all: &'a [Pose2], anchor: TargetAnchor) -> Self {
        let deltas = &all[WINDOW * block..WINDOW * (block + 1)];
        let earlier = (anchor == TargetAnchor::Proposal).then(|| &all[..WINDOW * block]);
        BlockRequest { clip, block, deltas, earlier }
    }
}

/// The agent-grid steps of block `block`'s window.
pub fn block_steps(block: usize) -> [usize; WINDOW] {
    std::array::from_fn(|k| T0 + WINDOW * block + k + 1)
}

/// The ego poses (rig(t0)) of block `block` under `deltas`: integrated from the GT pose at the
/// start of the window, or from where `earlier` (the proposal's earlier Δ-poses) leads from t0.
pub fn block_poses(
    clip: &Clip,
    block: usize,
    deltas: &[Pose2],
    earlier: Option<&[Pose2]>,
) -> Result<[Pose2; WINDOW]> {
    if block >= MAX_BLOCKS {
        bail!("clip {}: block {block} is past the {MAX_BLOCKS} blocks of the 6.4 s future", clip.id);
    }
    if deltas.len() != WINDOW {
        bail!("clip {}: block {block} has {} Δ-poses, expected {WINDOW}", clip.id, deltas.len());
    }
    if let Some(i) = deltas.iter().position(|d| !(d.x.is_finite() && d.y.is_finite() && d.yaw.is_finite())) {
        bail!("clip {}: block {block} Δ-pose {i} is not finite", clip.id);
    }
    let start = match earlier {
        None => gt_ego_pose(clip, T0 + WINDOW * block),
        Some(e) if e.len() == WINDOW * block => {
            integrate(&gt_ego_pose(clip, T0), e).last().copied().unwrap_or_else(|| gt_ego_pose(clip, T0))
        }
        Some(e) => bail!(
            "clip {}: block {block} follows {} earlier Δ-poses, expected {}",
            clip.id,
            e.len(),
            WINDOW * block
        ),
    };
    let poses = integrate(&start, deltas);
    Ok(std::array::from_fn(|k| poses[k]))
}

/// The re-centred window of one request, keeping the `n` nearest agents.
pub fn block_window(req: &BlockRequest, n: usize) -> Result<Window> {
    let poses = block_poses(req.clip, req.block, req.deltas, req.earlier)?;
    Ok(build_window(&req.clip.agents, &block_steps(req.block), &poses, n))
}

/// Windows of many requests, built in parallel (row order kept).
pub fn block_windows(reqs: &[BlockRequest], n: usize) -> Result<Vec<Window>> {
    reqs.par_iter().map(|r| block_window(r, n)).collect()
}

/// Target LWM tokens `[R, M, d]` for `reqs`, encoded as one batch. The result keeps its graph
/// (the paper trains the encoder jointly in Stage 1); `detach()` it for fixed targets.
pub fn action_conditioned_targets(
    lwm: &LatentWorldModel,
    reqs: &[BlockRequest],
    dev: &Device,
) -> Result<Tensor> {
    let windows = block_windows(reqs, lwm.cfg.agents)?;
    let refs: Vec<&Window> = windows.iter().collect();
    Ok(lwm.encode(&WindowBatch::new(&refs, dev)?)?)
}
