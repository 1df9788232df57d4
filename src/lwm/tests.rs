//! Tests of the LWM: shapes, masking invariance, shared parameters, gradients, determinism,
//! action-conditioned re-centring.
use candle_core::{Device, Tensor};
use candle_nn::VarMap;

use super::features::{history_window, Window, WindowBatch, FEATS, POS_SCALE, WINDOW};
use super::targets::{action_conditioned_targets, block_poses, block_window, BlockRequest};
use super::{LatentWorldModel, PREFIX};
use crate::config::LwmConfig;
use crate::data::fixtures::toy_clip;
use crate::geometry::{deltas, Pose2};
use crate::nn::params::{seeded_varbuilder, sorted_params};

fn cfg() -> LwmConfig {
    LwmConfig { d_lwm: 32, agents: 8, queries: 2, mlp_blocks: 2, heads: 4, ..LwmConfig::default() }
}

fn model(cfg: &LwmConfig, seed: u64) -> (LatentWorldModel, VarMap) {
    let vm = VarMap::new();
    let m = LatentWorldModel::new(cfg, seeded_varbuilder(&vm, seed, &Device::Cpu).pp(PREFIX)).unwrap();
    (m, vm)
}

fn batch(ws: &[&Window]) -> WindowBatch {
    WindowBatch::new(ws, &Device::Cpu).unwrap()
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// A clip with a few more agents than the toy fixture, some partially observed.
fn busy_clip() -> crate::data::Clip {
    let mut c = toy_clip("busy", 8.0, 0.05, None);
    for j in 0..4 {
        let mut a = c.agents[0].clone();
        for (s, st) in a.states.iter_mut().enumerate() {
            st[0] += 6.0 * j as f32 - 10.0;
            st[1] += 3.5 * (j as f32 - 1.5) + 0.02 * s as f32;
            st[2] = 0.1 * j as f32;
        }
        if j == 2 {
            a.valid = (0..a.valid.len()).map(|s| s % 3 != 0).collect();
            for s in (0..a.valid.len()).filter(|s| s % 3 == 0) {
                a.states[s] = [0.0; 7];
            }
        }
        a.class = crate::data::AgentClass::from_u8(j as u8 % 6).unwrap();
        c.agents.push(a);
    }
    c
}

/// A window with every one of the N slots occupied (so a batch with it keeps all N slots).
fn full_window(n: usize) -> Window {
    let mut c = busy_clip();
    let base = c.agents[0].clone();
    while c.agents.len() < n {
        let mut a = base.clone();
        let k = c.agents.len() as f32;
        for st in a.states.iter_mut() {
            st[0] += 7.0 * k;
            st[1] -= 2.0 * k;
        }
        c.agents.push(a);
    }
    let w = history_window(&c, n);
    assert_eq!(w.present(), n);
    w
}

/// Row `i` of a `[B, …]` output.
fn row(t: &Tensor, i: usize) -> Vec<f32> {
    flat(&t.get(i).unwrap())
}

#[test]
fn output_shapes() {
    let c = cfg();
    let (m, _) = model(&c, 0);
    let w = history_window(&busy_clip(), c.agents);
    let (agents, lwm) = m.forward(&batch(&[&w, &w, &w])).unwrap();
    // The batch keeps only as many agent slots as its fullest window has agents.
    assert_eq!(agents.dims(), &[3, w.present(), c.d_lwm]);
    assert_eq!(lwm.dims(), &[3, c.queries, c.d_lwm]);
    assert!(flat(&lwm).iter().all(|v| v.is_finite()));
    let full = full_window(c.agents);
    let (agents, _) = m.forward(&batch(&[&w, &full])).unwrap();
    assert_eq!(agents.dims(), &[2, c.agents, c.d_lwm]);
}

#[test]
fn padding_agents_and_invalid_timesteps_are_masked() {
    let c = cfg();
    let (m, _) = model(&c, 1);
    let w = history_window(&busy_clip(), c.agents);
    assert!(w.present() < c.agents, "the test needs padding slots");
    // Batched with a full window, `w` runs with N − present padding slots.
    let full = full_window(c.agents);
    let base = m.forward(&batch(&[&w, &full])).unwrap();
    // Garbage in every padding slot (features, class) and in every invalid timestep of present
    // agents: the output must not move.
    let mut g = w.clone();
    for a in 0..g.n {
        for k in 0..WINDOW {
            if g.agent_valid[a] == 0.0 || g.step_valid[a * WINDOW + k] == 0.0 {
                for (j, v) in g.feats[(a * WINDOW + k) * FEATS..][..FEATS].iter_mut().enumerate() {
                    *v = 3.0 + (a * 7 + k * 3 + j) as f32 * 0.37;
                }
            }
        }
        if g.agent_valid[a] == 0.0 {
            g.class[a] = 5;
        }
    }
    assert!(g.feats[..w.present() * WINDOW * FEATS] != w.feats[..w.present() * WINDOW * FEATS]);
    let garbled = m.forward(&batch(&[&g, &full])).unwrap();
    assert_eq!(row(&base.1, 0), row(&garbled.1, 0), "LWM tokens changed with padding contents");
    assert_eq!(row(&base.0, 0), row(&garbled.0, 0), "agent tokens changed with padding contents");
    // Padding agent tokens are exactly zero.
    let toks = row(&base.0, 0);
    assert!(toks[w.present() * c.d_lwm..].iter().all(|&v| v == 0.0));
    // Fewer padding slots (the window alone keeps only its own agents) give the same tokens.
    let alone = m.forward(&batch(&[&w])).unwrap();
    assert!(max_diff(&row(&alone.1, 0), &row(&base.1, 0)) <= 1e-6);
    assert!(max_diff(&row(&alone.0, 0), &toks[..w.present() * c.d_lwm]) <= 1e-6);
    // Removing a present agent changes the LWM (it is not ignored), but not the other agents'
    // tokens: the temporal encoder is per agent.
    let mut fewer = w.clone();
    let last = w.present() - 1;
    fewer.agent_valid[last] = 0.0;
    fewer.step_valid[last * WINDOW..(last + 1) * WINDOW].fill(0.0);
    fewer.feats[last * WINDOW * FEATS..(last + 1) * WINDOW * FEATS].fill(0.0);
    fewer.agent_ids.pop();
    let f = m.forward(&batch(&[&fewer])).unwrap();
    assert!(max_diff(&row(&f.1, 0), &row(&base.1, 0)) > 1e-4);
    assert!(max_diff(&row(&f.0, 0), &toks[..last * c.d_lwm]) <= 1e-6);
    // A scene with no agents at all gives finite tokens that do not depend on padding contents.
    let mut empty = w.clone();
    empty.agent_valid.fill(0.0);
    empty.step_valid.fill(0.0);
    let mut empty_g = g.clone();
    empty_g.agent_valid.fill(0.0);
    empty_g.step_valid.fill(0.0);
    let (e1, e2) =
        (m.encode(&batch(&[&empty, &full])).unwrap(), m.encode(&batch(&[&empty_g, &full])).unwrap());
    assert_eq!(row(&e1, 0), row(&e2, 0));
    assert!(flat(&e1).iter().all(|v| v.is_finite()));
    // Alone, the empty scene is a batch with no agent to compute: zero agent tokens, the same
    // LWM tokens as beside a full window.
    let (agents, lwm) = m.forward(&batch(&[&empty])).unwrap();
    assert_eq!((agents.dim(0).unwrap(), agents.dim(2).unwrap()), (1, c.d_lwm));
    assert!(flat(&agents).iter().all(|&v| v == 0.0));
    assert!(max_diff(&row(&lwm, 0), &row(&e1, 0)) <= 1e-6);
}

#[test]
fn batch_rows_are_independent() {
    let c = cfg();
    let (m, _) = model(&c, 2);
    let a = history_window(&busy_clip(), c.agents);
    let b = history_window(&toy_clip("t", 12.0, -0.1, None), c.agents);
    let ab = flat(&m.encode(&batch(&[&a, &b])).unwrap());
    let solo_b = flat(&m.encode(&batch(&[&b])).unwrap());
    assert!(max_diff(&ab[ab.len() / 2..], &solo_b) <= 1e-6);
    // Bit for bit, whatever the neighbours: windows with 1 to N present agents, alone and in
    // batches of different make-up (the encoder packs present agents, so each window's rows start
    // at a different place in the batch).
    let full = full_window(c.agents);
    let mut ws: Vec<Window> = (1..=c.agents)
        .map(|k| {
            let mut w = full.clone();
            for a in k..w.n {
                w.agent_valid[a] = 0.0;
                w.step_valid[a * WINDOW..(a + 1) * WINDOW].fill(0.0);
            }
            w.agent_ids.truncate(k);
            w
        })
        .collect();
    ws.push(a.clone());
    ws.push(b.clone());
    let solo: Vec<(Vec<f32>, Vec<f32>)> = ws
        .iter()
        .map(|w| {
            let (agents, lwm) = m.forward(&batch(&[w])).unwrap();
            (flat(&agents)[..w.present() * c.d_lwm].to_vec(), flat(&lwm))
        })
        .collect();
    for order in [vec![0, 1, 2, 3], vec![3, 2, 1, 0], vec![1, 3, 0, 2, 1]] {
        let order: Vec<usize> = order.into_iter().flat_map(|i| [i, ws.len() - 1 - i]).collect();
        let refs: Vec<&Window> = order.iter().map(|&i| &ws[i]).collect();
        let (agents, lwm) = m.forward(&batch(&refs)).unwrap();
        for (j, &i) in order.iter().enumerate() {
            let k = ws[i].present() * c.d_lwm;
            assert_eq!(row(&agents, j)[..k], solo[i].0, "agent tokens of window {i} at {j} of {order:?}");
            assert_eq!(row(&lwm, j), solo[i].1, "LWM tokens of window {i} at {j} of {order:?}");
        }
    }
}

#[test]
fn compressor_shares_one_set_of_layer_weights() {
    let count = |layers: usize| {
        let c = LwmConfig { compressor_layers: layers, ..cfg() };
        let (_, vm) = model(&c, 0);
        let ps = sorted_params(&vm);
        let comp: Vec<_> = ps.iter().filter(|(n, _)| n.starts_with("lwm.compressor.")).collect();
        let layer_names: Vec<_> =
            comp.iter().filter(|(n, _)| n.contains(".layer.")).map(|(n, _)| n.clone()).collect();
        (comp.iter().map(|(_, v)| v.elem_count()).sum::<usize>(), layer_names)
    };
    let (n4, names4) = count(4);
    let (n1, names1) = count(1);
    assert_eq!(n4, n1, "4 applications must not add parameters");
    assert_eq!(names4, names1);
    // By hand: queries + query_pos (2·M·d), agent_pos (N·d), out_norm (2d), and one layer:
    // two norms (4d), q/k/v/o (4d² + 3d: the key projection has no bias), FFN norm + d→h→d
    // (2d + dh + h + hd + d).
    let c = cfg();
    let (d, h, m, n) = (c.d_lwm, c.d_lwm * c.ffn_mult, c.queries, c.agents);
    let want = 2 * m * d + n * d + 2 * d + 4 * d + 4 * d * d + 3 * d + 2 * d + d * h + h + h * d + d;
    assert_eq!(n4, want);
}

#[test]
fn every_parameter_gets_a_gradient() {
    let c = cfg();
    let (m, vm) = model(&c, 3);
    let clip = busy_clip();
    let w0 = history_window(&clip, c.agents);
    let gt: Vec<Pose2> = deltas(&Pose2::IDENTITY, &clip.future_poses()[..10]);
    let w1 =
        block_window(&BlockRequest { clip: &clip, block: 0, deltas: &gt, earlier: None }, c.agents).unwrap();
    // Every class appears somewhere so each agent-type row can receive gradient.
    let mut w2 = w0.clone();
    for (a, cl) in w2.class.iter_mut().enumerate().take(w0.present()) {
        *cl = (a as u32 + 2) % 6;
    }
    let (agents, lwm) = m.forward(&batch(&[&w0, &w1, &w2])).unwrap();
    // A random linear read-out: sum(LN(x)) alone has zero gradient through the final norm.
    let r1 = Tensor::from_vec(
        (0..lwm.elem_count()).map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.1).collect(),
        lwm.dims(),
        &Device::Cpu,
    )
    .unwrap();
    let r2 = Tensor::from_vec(
        (0..agents.elem_count()).map(|i| ((i * 13 % 7) as f32 - 3.0) * 0.1).collect(),
        agents.dims(),
        &Device::Cpu,
    )
    .unwrap();
    let loss = ((lwm * r1).unwrap().sum_all().unwrap() + (agents * r2).unwrap().sum_all().unwrap()).unwrap();
    let grads = loss.backward().unwrap();
    let ps = sorted_params(&vm);
    assert!(ps.len() > 20);
    for (name, v) in &ps {
        let g = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient"));
        let mx = g.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(mx > 0.0, "{name}: zero gradient");
        // Every row of the type embedding and of the time embedding is reached.
        if name.ends_with("type_emb") || name.ends_with("time_emb") {
            let rows = g.abs().unwrap().sum(1).unwrap().to_vec1::<f32>().unwrap();
            assert!(rows.iter().all(|&r| r > 0.0), "{name}: a row without gradient: {rows:?}");
        }
    }
}

#[test]
fn deterministic_for_a_seed() {
    let c = cfg();
    let w = history_window(&busy_clip(), c.agents);
    let run = |seed| flat(&model(&c, seed).0.encode(&batch(&[&w])).unwrap());
    assert_eq!(run(5), run(5));
    assert_ne!(run(5), run(6));
}

#[test]
fn recentring_along_a_block_by_hand() {
    // Toy clip: ego straight at 10 m/s; the lead is 20 m ahead at the same speed: world x = 20 + 10 τ.
    let clip = toy_clip("c", 10.0, 0.0, None);
    // GT actions: every frame sees the lead exactly 20 m ahead, heading 0.
    let gt = deltas(&clip.future_poses()[9], &clip.future_poses()[10..20]);
    let w = block_window(&BlockRequest { clip: &clip, block: 1, deltas: &gt, earlier: None }, 4).unwrap();
    // By then the kerb pedestrian at (30, 7) is nearer than the lead (slots are nearest first).
    assert_eq!(w.agent_ids, vec![1, 0]);
    let lead = |w: &Window| w.agent_ids.iter().position(|&i| i == 0).unwrap();
    for k in 0..WINDOW {
        let f = w.feat(lead(&w), k);
        assert!((f[0] as f64 * POS_SCALE - 20.0).abs() < 1e-3 && f[1].abs() < 1e-5, "frame {k}: {f:?}");
        assert!(f[2].abs() < 1e-6 && (f[3] - 1.0).abs() < 1e-6);
    }
    // Stop at the start pose (Δ = 0) of block 1, which is the GT pose at t0 + 1.0 s = (10, 0, 0):
    // frame k (time t0 + 1.0 + 0.1(k+1)) sees the lead at 20 + 10 (1.1 + 0.1k) − 10 = 21 + k m.
    let stop = vec![Pose2::IDENTITY; 10];
    let w = block_window(&BlockRequest { clip: &clip, block: 1, deltas: &stop, earlier: None }, 4).unwrap();
    for k in 0..WINDOW {
        let x = w.feat(lead(&w), k)[0] as f64 * POS_SCALE;
        assert!((x - (21.0 + k as f64)).abs() < 1e-3, "frame {k}: {x}");
    }
    // Turn left 90° in place in the first step of block 0, then hold: the ego's x axis is world
    // +y, so the lead (world (20 + 10 τ, 0), heading 0, velocity (10, 0)) appears on the right:
    // local (0, −(20 + 10 τ)), heading −90°, velocity (0, −10).
    let mut turn = vec![Pose2::IDENTITY; 10];
    turn[0] = Pose2::new(0.0, 0.0, std::f64::consts::FRAC_PI_2);
    let poses = block_poses(&clip, 0, &turn, None).unwrap();
    assert!(poses.iter().all(|p| (p.yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-12 && p.x == 0.0));
    let w = block_window(&BlockRequest { clip: &clip, block: 0, deltas: &turn, earlier: None }, 4).unwrap();
    for k in 0..WINDOW {
        let f = w.feat(lead(&w), k);
        let tau = 0.1 * (k + 1) as f64;
        assert!((f[0] as f64 * POS_SCALE).abs() < 1e-3, "frame {k}: {f:?}");
        assert!((f[1] as f64 * POS_SCALE + 20.0 + 10.0 * tau).abs() < 1e-3, "frame {k}: {f:?}");
        assert!((f[2] + 1.0).abs() < 1e-6 && f[3].abs() < 1e-6, "heading −90°: {f:?}");
        assert!(f[6].abs() < 1e-6 && (f[7] as f64 * 10.0 + 10.0).abs() < 1e-4, "velocity: {f:?}");
    }
    // Bad requests name the clip and block.
    let msg = format!(
        "{:#}",
        block_window(&BlockRequest { clip: &clip, block: 6, deltas: &stop, earlier: None }, 4).unwrap_err()
    );
    assert!(msg.contains("clip c") && msg.contains("block 6"), "{msg}");
    let msg = format!(
        "{:#}",
        block_window(&BlockRequest { clip: &clip, block: 0, deltas: &stop[..3], earlier: None }, 4)
            .unwrap_err()
    );
    assert!(msg.contains("3 Δ-poses"), "{msg}");
}

/// `target_anchor = "proposal"`: a block starts where the proposal's earlier blocks put the ego,
/// so a proposal that stood still for a second still stands at t0 when block 1 starts, and
/// sees the lead 10 m further away than the GT-anchored target (which restarts at the GT pose).
#[test]
fn the_proposal_anchor_integrates_along_the_proposal_across_blocks() {
    use crate::config::TargetAnchor;
    // Ego and lead at 10 m/s, the lead 20 m ahead: world x = 20 + 10 τ.
    let clip = toy_clip("c", 10.0, 0.0, None);
    let fut = clip.future_poses();
    // Stand still for block 0, then drive the GT motion of block 1.
    let mut all = vec![Pose2::IDENTITY; 10];
    all.extend(deltas(&fut[9], &fut[10..20]));
    let lead = |w: &Window| w.agent_ids.iter().position(|&i| i == 0).unwrap();
    let x = |anchor| {
        let w = block_window(&BlockRequest::of_proposal(&clip, 1, &all, anchor), 4).unwrap();
        (0..WINDOW).map(|k| w.feat(lead(&w), k)[0] as f64 * POS_SCALE).collect::<Vec<f64>>()
    };
    // GT anchor: block 1 starts at (10, 0), the GT motion keeps the lead 20 m ahead.
    assert!(x(TargetAnchor::Gt).iter().all(|v| (v - 20.0).abs() < 1e-3), "{:?}", x(TargetAnchor::Gt));
    // Proposal anchor: it starts at (0, 0), 10 m behind, and keeps that gap.
    assert!(
        x(TargetAnchor::Proposal).iter().all(|v| (v - 30.0).abs() < 1e-3),
        "{:?}",
        x(TargetAnchor::Proposal)
    );
    // Poses across blocks: the integration of the whole proposal from t0.
    let p = block_poses(&clip, 1, &all[10..], Some(&all[..10])).unwrap();
    let whole = crate::geometry::integrate(&Pose2::IDENTITY, &all);
    for (a, b) in p.iter().zip(&whole[10..]) {
        assert!((a.x - b.x).abs() < 1e-9 && (a.y - b.y).abs() < 1e-9 && (a.yaw - b.yaw).abs() < 1e-12);
    }
    let msg = format!("{:#}", block_poses(&clip, 2, &all[10..], Some(&all[..10])).unwrap_err());
    assert!(msg.contains("10 earlier Δ-poses, expected 20"), "{msg}");
}

#[test]
fn batched_targets_match_single_rows() {
    let c = cfg();
    let (m, _) = model(&c, 4);
    let clips = [busy_clip(), toy_clip("t", 12.0, -0.1, None)];
    let acts: Vec<Vec<Pose2>> =
        (0..3).map(|i| vec![Pose2::new(0.8 + 0.2 * i as f64, 0.0, 0.01 * i as f64); 10]).collect();
    let mut reqs = Vec::new();
    for clip in &clips {
        for (t, a) in acts.iter().enumerate() {
            reqs.push(BlockRequest { clip, block: t, deltas: a, earlier: None });
        }
    }
    let all = action_conditioned_targets(&m, &reqs, &Device::Cpu).unwrap();
    assert_eq!(all.dims(), &[6, c.queries, c.d_lwm]);
    for (i, r) in reqs.iter().enumerate() {
        let one = action_conditioned_targets(&m, std::slice::from_ref(r), &Device::Cpu).unwrap();
        assert!(max_diff(&flat(&all.get(i).unwrap()), &flat(&one)) <= 1e-6);
    }
}

#[test]
fn save_and_load_round_trip() {
    let c = cfg();
    let (m, vm) = model(&c, 7);
    let d = tempfile::tempdir().unwrap();
    m.save(d.path(), &vm).unwrap();
    let vm2 = VarMap::new();
    let m2 = LatentWorldModel::load(d.path(), &vm2, &Device::Cpu).unwrap();
    assert_eq!(m2.cfg, c);
    let w = history_window(&busy_clip(), c.agents);
    assert_eq!(flat(&m.encode(&batch(&[&w])).unwrap()), flat(&m2.encode(&batch(&[&w])).unwrap()));
}

pub(crate) mod pretraining {
    use super::*;
    use crate::config::Config;
    use crate::data::clip::{AgentClass, AgentTrack, DT, STEPS, T0};
    use crate::data::{Manifest, ShardWriter};
    use crate::lwm::forecast::{forecast_sample, ForecastBatch, Forecaster, DISP_SCALE};

    /// Toy clips with an extra agent that brakes, so a forecaster has something to beat CV on.
    pub(crate) fn clips(n: usize, offset: usize) -> Vec<crate::data::Clip> {
        (0..n)
            .map(|i| {
                let k = (i + offset) as f32;
                let mut c = toy_clip(
                    &format!("c{}", i + offset),
                    6.0 + (k * 1.7) % 8.0,
                    ((k * 0.37) % 0.2) - 0.1,
                    None,
                );
                let v0 = 8.0 + k % 5.0;
                let brake = AgentTrack {
                    class: AgentClass::Vehicle,
                    states: (0..STEPS)
                        .map(|s| {
                            let t = (s as f32 - T0 as f32) * DT as f32 + 1.5;
                            let v = (v0 - 2.0 * t).max(0.0);
                            let x = if v > 0.0 { v0 * t - t * t } else { v0 * v0 / 4.0 };
                            [-15.0 + x, 3.5, 0.0, 4.5, 1.9, v, 0.0]
                        })
                        .collect(),
                    valid: vec![true; STEPS],
                };
                c.agents.push(brake);
                c
            })
            .collect()
    }

    pub(crate) fn dataset(dir: &std::path::Path) {
        let mut m = Manifest::new("test", 0, serde_json::json!({}), vec![]);
        for (split, cl) in [("train", clips(12, 0)), ("val", clips(4, 100))] {
            let mut w = ShardWriter::new(dir, split);
            w.write(&cl).unwrap();
            let (name, info) = w.finish();
            m.splits.insert(name, info);
        }
        m.write(dir).unwrap();
    }

    pub(crate) fn tiny_cfg() -> Config {
        let mut c = Config::default();
        c.lwm = LwmConfig {
            d_lwm: 16,
            agents: 4,
            heads: 2,
            mlp_blocks: 1,
            ffn_mult: 2,
            horizon: 10,
            pretrain: crate::config::RunConfig {
                steps: 12,
                batch: 8,
                warmup: 2,
                log_every: 3,
                val_every: 6,
                checkpoint_every: 6,
                ..Default::default()
            },
            probe_agents: 2,
            probe_steps: 5,
            ..LwmConfig::default()
        };
        c
    }

    #[test]
    fn forecast_targets_by_hand() {
        // Straight 10 m/s ego, lead at the same speed: every displacement is 1 m per step forward
        // and constant velocity is exact (also for the pedestrian drifting at 0.1 m/s).
        let clip = toy_clip("c", 10.0, 0.0, None);
        for anchor in [0, 1, 3] {
            let s = forecast_sample(&clip, anchor, 4, 5);
            let lead = s.window.agent_ids.iter().position(|&i| i == 0).unwrap();
            for j in 0..5 {
                let o = (lead * 5 + j) * 2;
                assert!(
                    (s.target[o] - (j + 1) as f32).abs() < 1e-3 && s.target[o + 1].abs() < 1e-4,
                    "{anchor} {j}"
                );
                assert!((s.ego_target[2 * j] - (j + 1) as f32).abs() < 1e-3);
                assert!((s.ego_cv[2 * j] - s.ego_target[2 * j]).abs() < 1e-3);
            }
            for (t, c) in s.target.iter().zip(&s.cv) {
                assert!((t - c).abs() < 1e-3, "anchor {anchor}: CV should be exact here");
            }
            assert_eq!(s.target_valid.iter().sum::<f32>(), 10.0, "lead + pedestrian, 5 steps each");
        }
    }

    #[test]
    fn forecaster_gets_gradients_everywhere() {
        let c = LwmConfig { probe_agents: 2, ..tiny_cfg().lwm };
        let vm = VarMap::new();
        let f = Forecaster::new(&c, seeded_varbuilder(&vm, 0, &Device::Cpu)).unwrap();
        let cl = clips(3, 0);
        let samples: Vec<_> =
            cl.iter().enumerate().map(|(i, x)| forecast_sample(x, i, c.agents, c.horizon)).collect();
        let refs: Vec<_> = samples.iter().collect();
        let b = ForecastBatch::new(&refs, c.horizon, &Device::Cpu).unwrap();
        // Targets are scaled into DISP_SCALE units.
        let t: Vec<f32> = flat(&b.target);
        assert!((t[0] as f64 * DISP_SCALE - samples[0].target[0] as f64).abs() < 1e-5);
        let grads = f.loss(&b).unwrap().backward().unwrap();
        for (name, v) in sorted_params(&vm) {
            let g = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient"));
            assert!(
                g.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0,
                "{name}: zero gradient"
            );
        }
    }
}

/// The auxiliary box loss alone reaches every LWM parameter (the compressor included: it is the
/// bottleneck the loss exists to train) and every parameter of the decoder.
#[test]
fn box_loss_reaches_the_whole_lwm() {
    use super::boxes::{targets, BoxDecoder, BOX};
    let c = LwmConfig { probe_agents: 3, ..cfg() };
    let vm = VarMap::new();
    let vb = seeded_varbuilder(&vm, 5, &Device::Cpu);
    let m = LatentWorldModel::new(&c, vb.pp(PREFIX)).unwrap();
    let dec = BoxDecoder::new(&c, vb.pp("aux")).unwrap();
    let clip = busy_clip();
    let w0 = history_window(&clip, c.agents);
    let mut w1 = w0.clone();
    for (a, cl) in w1.class.iter_mut().enumerate().take(w0.present()) {
        *cl = (a as u32 + 2) % 6;
    }
    let (mut boxes, mut present) = (Vec::new(), Vec::new());
    for w in [&w0, &w1] {
        let (b, e) = targets(w, 3);
        boxes.extend(b);
        present.extend(e);
    }
    assert_eq!(present.iter().sum::<f32>(), 6.0, "the busy clip has ≥ 3 agents seen at t0");
    let boxes = Tensor::from_vec(boxes, (2, 3, BOX), &Device::Cpu).unwrap();
    let present = Tensor::from_vec(present, (2, 3), &Device::Cpu).unwrap();
    let tokens = m.encode(&batch(&[&w0, &w1])).unwrap();
    let grads = dec.loss(&tokens, &boxes, &present).unwrap().backward().unwrap();
    let ps = sorted_params(&vm);
    assert!(
        ps.iter().any(|(n, _)| n.starts_with("aux.")) && ps.iter().any(|(n, _)| n.contains("compressor"))
    );
    for (name, v) in &ps {
        let g = grads.get(v.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient"));
        let mx = g.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(mx > 0.0, "{name}: zero gradient");
    }
}
