//! A synthetic clip's world, rebuilt at t0 from its generator seed and scenario through the same
//! builder and stepping as `data synth`, and the observation a planner gets at any instant of a
//! closed-loop run: a [`Clip`] made by the synthesiser's own [`to_clip`] from the closed-loop
//! history, whose future part is unknown (NaN poses, no agent observed), so nothing can read it.
use std::collections::VecDeque;

use anyhow::{bail, Context, Result};

use crate::config::Config;
use crate::data::clip::{Clip, Scenario, FUT, HIST, T0};
use crate::data::Dataset;
use crate::geometry::Pose2;
use crate::rng::rng_for;
use crate::world::scenarios;
use crate::world::scene::Scene;
use crate::world::sim::{to_clip, Frame, World};
use crate::world::synth::render_cameras;

/// The generator name `data synth` writes into the manifest.
pub const SYNTH_GENERATOR: &str = "lcdrive-synth";

/// The configuration `data synth` ran with (the manifest's copy): the world, cameras, agent
/// count and ego box of every rebuilt clip follow it, not the evaluation's config.
pub fn generator_config(ds: &Dataset) -> Result<Config> {
    let m = &ds.manifest;
    if m.generator != SYNTH_GENERATOR {
        bail!(
            "{}: closed-loop evaluation needs clips of the synthetic world (generator `{SYNTH_GENERATOR}`), \
             this dataset was written by `{}`",
            ds.dir.display(),
            m.generator
        );
    }
    serde_json::from_value(m.generator_config.clone())
        .with_context(|| format!("{}: manifest.json: field generator_config", ds.dir.display()))
}

/// The synthesiser's stream index of clip `id` of `split`: `data synth` names clip i of a split
/// `{split}-{i:06}` and numbers the streams over train, val, then test.
pub fn stream_index(gen: &Config, split: &str, id: &str) -> Result<u64> {
    let i: u64 =
        id.strip_prefix(split).and_then(|r| r.strip_prefix('-')).and_then(|n| n.parse().ok()).with_context(
            || format!("clip {id}: not a `data synth` id of split `{split}` ({split}-NNNNNN)"),
        )?;
    let (n, base) = match split {
        "train" => (gen.data.train_clips as u64, 0),
        "val" => (gen.data.val_clips as u64, gen.data.train_clips as u64),
        "test" => (gen.data.test_clips as u64, (gen.data.train_clips + gen.data.val_clips) as u64),
        _ => bail!("clip {id}: split `{split}` is not one `data synth` writes"),
    };
    if i >= n {
        bail!("clip {id}: index {i} beyond the generator's {n} {split} clips");
    }
    Ok(base + i)
}

/// A clip's world at t0 with what the synthesiser had recorded by then.
#[derive(Clone)]
pub struct Rebuilt {
    pub world: World,
    /// The 16 recorded instants t0 − 1.5 … t0 (world frame).
    pub history: Vec<Frame>,
    /// The camera scenes of the last `camera.frames` instants up to t0, oldest first.
    pub scenes: VecDeque<(Scene, Pose2)>,
}

/// Rebuild stream `index` of `scenario` as `data synth` simulates it, up to t0.
pub fn rebuild(gen: &Config, scenario: Scenario, index: u64) -> Rebuilt {
    let setup = scenarios::build(scenario, gen, &mut rng_for(gen.seed, "synth", index));
    let mut world = setup.world;
    let first_cam = (T0 + 1).saturating_sub(gen.camera.frames);
    let mut scenes = VecDeque::new();
    let mut at_t0 = None;
    let frames = world.run(gen, |k, w: &mut World| {
        if gen.camera.enabled && k >= first_cam && k <= T0 {
            scenes.push_back((w.scene(), w.ego.pose(&w.road)));
        }
        if k == T0 {
            at_t0 = Some(w.clone());
        }
    });
    Rebuilt { world: at_t0.expect("t0 is recorded"), history: frames[..=T0].to_vec(), scenes }
}

/// What a planner sees now: the clip the synthesiser would write if `now` were t0. `history`
/// holds the last 16 instants (oldest first, the last is now), `scenes` the last camera frames
/// (empty: no cameras). The future fields are unknown: `ego_future` is NaN and no agent is
/// observed after now, so a planner that reads them produces NaN (refused) or nothing.
pub fn observation(
    gen: &Config,
    id: &str,
    scenario: Scenario,
    history: &[Frame],
    world: &World,
    scenes: &VecDeque<(Scene, Pose2)>,
) -> Clip {
    assert_eq!(history.len(), HIST, "an observation needs the last {HIST} instants");
    let nan = f64::NAN;
    let unknown = Frame {
        t: nan,
        ego: Pose2::new(nan, nan, nan),
        ego_s: nan,
        ego_v: nan,
        ego_a: nan,
        agents: vec![(Pose2::new(nan, nan, nan), nan, nan); world.agents.len()],
    };
    let mut frames = history.to_vec();
    frames.extend(std::iter::repeat_n(unknown, FUT));
    let mut clip = to_clip(id.to_string(), scenario, &frames, world, gen, None);
    let scenes: Vec<(Scene, Pose2)> = scenes.iter().cloned().collect();
    clip.cameras = render_cameras(gen, &scenes);
    clip
}

/// The parts of a stored clip known at t0 (history, agents' past, map, cameras, ego box) must
/// equal the rebuilt observation's; the error names the clip and the first field that differs
/// (a dataset synthesised by another version of the world cannot be driven closed loop).
pub fn check_matches(stored: &Clip, rebuilt: &Clip) -> Result<()> {
    let fail = |field: &str| {
        bail!(
            "clip {}: field {field}: the rebuilt world at t0 differs from the stored clip \
             (synthesised by another version of the world or config? re-run `data synth`)",
            stored.id
        )
    };
    if stored.scenario != rebuilt.scenario {
        return fail("scenario");
    }
    if stored.ego_hist != rebuilt.ego_hist {
        return fail("ego_hist");
    }
    // Shards store the box and the map as f32.
    let f = |v: f64| v as f32;
    let (a, b) = (stored.ego_dims, rebuilt.ego_dims);
    if [f(a.length), f(a.width), f(a.rear_axle_to_center)]
        != [f(b.length), f(b.width), f(b.rear_axle_to_center)]
    {
        return fail("ego_dims");
    }
    if stored.agents.len() != rebuilt.agents.len() {
        return fail("agent_states (agent count)");
    }
    for (a, b) in stored.agents.iter().zip(&rebuilt.agents) {
        if a.class != b.class {
            return fail("agent_class");
        }
        if a.valid[..=T0] != b.valid[..=T0] {
            return fail("agent_valid");
        }
        if a.states[..=T0] != b.states[..=T0] {
            return fail("agent_states");
        }
    }
    let rings = |m: &Option<crate::geometry::DrivableArea>| -> Vec<Vec<(f32, f32)>> {
        m.iter()
            .flat_map(|m| &m.polygons)
            .flat_map(|p| std::iter::once(&p.exterior).chain(&p.holes))
            .map(|r| r.iter().map(|&(x, y)| (f(x), f(y))).collect())
            .collect()
    };
    if stored.map.is_some() != rebuilt.map.is_some() || rings(&stored.map) != rings(&rebuilt.map) {
        return fail("map");
    }
    if stored.cameras != rebuilt.cameras {
        return fail("camera");
    }
    Ok(())
}
