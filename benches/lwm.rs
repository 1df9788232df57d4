//! LWM throughput: windows encoded per second (N agents × 10 frames → M tokens), forward only and
//! forward + backward + AdamW, and action-conditioned target building (windows/s, features only
//! and features + encode). Every window has all N agent slots occupied.
//!
//! cargo bench --bench lwm
use std::time::Instant;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use lcdrive::config::LwmConfig;
use lcdrive::data::clip::{AgentClass, AgentTrack, Clip, DT, STEPS, T0};
use lcdrive::data::fixtures::toy_clip;
use lcdrive::geometry::Pose2;
use lcdrive::lwm::features::{history_window, Window, WindowBatch};
use lcdrive::lwm::targets::{action_conditioned_targets, block_windows, BlockRequest};
use lcdrive::lwm::{LatentWorldModel, PREFIX};
use lcdrive::nn::params::{seeded_varbuilder, sorted_params};
use lcdrive::train::optim::{AdamW, AdamWConfig};

/// The toy clip plus enough moving agents to fill `n` slots.
fn crowded_clip(id: usize, n: usize) -> Clip {
    let mut c = toy_clip(&format!("b{id}"), 8.0 + id as f32 % 5.0, 0.02, None);
    for j in c.agents.len()..n {
        let (x0, y0, v) = ((j % 8) as f32 * 12.0 - 40.0, (j / 8) as f32 * 3.5 - 14.0, (j % 5) as f32 * 2.0);
        c.agents.push(AgentTrack {
            class: AgentClass::from_u8((j % 6) as u8).unwrap(),
            states: (0..STEPS)
                .map(|s| {
                    let t = (s as f32 - T0 as f32) * DT as f32;
                    [x0 + v * t, y0, 0.0, 4.5, 1.9, v, 0.0]
                })
                .collect(),
            valid: vec![true; STEPS],
        });
    }
    c
}

/// Run `f` `reps` times; windows per second of wall time.
fn timed(reps: usize, per: usize, mut f: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<f64> {
    let t = Instant::now();
    for _ in 0..reps {
        f()?;
    }
    Ok((reps * per) as f64 / t.elapsed().as_secs_f64())
}

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let b = 32;
    let configs = [
        ("paper-size d=128 N=64", LwmConfig { d_lwm: 128, agents: 64, ..LwmConfig::default() }),
        ("demo d=64 N=32", LwmConfig { d_lwm: 64, agents: 32, ffn_mult: 2, ..LwmConfig::default() }),
    ];
    for (name, cfg) in configs {
        let clips: Vec<Clip> = (0..b).map(|i| crowded_clip(i, cfg.agents)).collect();
        let windows: Vec<Window> = clips.iter().map(|c| history_window(c, cfg.agents)).collect();
        assert!(windows.iter().all(|w| w.present() == cfg.agents));
        let refs: Vec<&Window> = windows.iter().collect();
        let batch = WindowBatch::new(&refs, &dev)?;
        let vm = VarMap::new();
        let lwm = LatentWorldModel::new(&cfg, seeded_varbuilder(&vm, 0, &dev).pp(PREFIX))?;
        let params = sorted_params(&vm);
        let n_params: usize = params.iter().map(|p| p.1.elem_count()).sum();

        lwm.encode(&batch)?; // warm-up
        let fwd = timed(5, b, || Ok(lwm.encode(&batch).map(|_| ())?))?;
        let mut opt = AdamW::new(params.clone(), AdamWConfig::default())?;
        let r = Tensor::ones((b, cfg.queries, cfg.d_lwm), candle_core::DType::F32, &dev)?;
        let train = timed(3, b, || {
            let loss = (lwm.encode(&batch)?.sqr()? * &r)?.mean_all()?;
            Ok(opt.step(&loss.backward()?, 1e-4, 1.0)?)
        })?;
        println!(
            "lwm {name:<22} ({n_params} params, batch {b}): forward {fwd:>6.0} windows/s   forward+backward+AdamW {train:>6.0} windows/s"
        );

        // Stage 1 builds K × B = 5 × 2 targets per clip: build (features only) and build + encode.
        let acts = vec![Pose2::new(0.9, 0.0, 0.005); 10];
        let reqs: Vec<BlockRequest> = clips
            .iter()
            .flat_map(|c| {
                (0..10).map(|i| BlockRequest { clip: c, block: i % 5, deltas: &acts, earlier: None })
            })
            .collect();
        let build = timed(5, reqs.len(), || Ok(block_windows(&reqs, cfg.agents).map(|_| ())?))?;
        let full = timed(1, reqs.len(), || Ok(action_conditioned_targets(&lwm, &reqs, &dev).map(|_| ())?))?;
        println!(
            "lwm {name:<22} targets ({} rows = 32 clips × K·B 10): build {build:>7.0} windows/s   build+encode {full:>6.0} windows/s",
            reqs.len()
        );
    }
    Ok(())
}
