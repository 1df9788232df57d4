//! `[data]`, `[data.limits]`, `[world]`, `[camera]`: the benchmark's size and shards, what the
//! shard reader accepts, the synthetic world and its cameras.
use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::check;

/// Dataset sizes and shard layout for `data synth`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Clips in the train split.
    pub train_clips: usize,
    /// Clips in the val split (learning curves, tuning).
    pub val_clips: usize,
    /// Held out: read by no training or tuning code, only by the final evaluations.
    pub test_clips: usize,
    /// Clips per safetensors shard.
    pub shard_size: usize,
    /// Agent tracks stored per clip (nearest first); the LWM encoder selects its N from these.
    pub max_agents: usize,
    /// What the shard reader accepts (`[data.limits]`).
    pub limits: DataLimits,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            train_clips: 256,
            val_clips: 64,
            test_clips: 64,
            shard_size: 64,
            max_agents: 32,
            limits: DataLimits::default(),
        }
    }
}

/// Plausibility limits the shard reader checks every clip against, besides finiteness: a unit
/// mix-up or a corrupt value is refused, naming clip, field and value, before it reaches training
/// or the metrics. Generous on purpose (they refuse the impossible, not the rare); all are
/// magnitudes in the rig(t0) frame.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DataLimits {
    /// |x| and |y| of every ego pose, agent state and map vertex (m).
    pub max_coordinate: f64,
    /// Length and width of agents and of the ego, and the ego's rear-axle-to-centre offset (m).
    pub max_size: f64,
    /// Ego speed and agent speed |(vx, vy)| (m/s).
    pub max_speed: f64,
    /// Ego longitudinal acceleration (m/s²).
    pub max_accel: f64,
    /// Ego yaw rate (rad/s).
    pub max_yaw_rate: f64,
    /// Yaw of ego poses and agent states (rad; unwrapped angles may pass ±π).
    pub max_yaw: f64,
    /// A clip's agent dependence, plain and key-only (m; an ADE between two 6.4 s futures).
    pub max_agent_dependence: f64,
}

impl Default for DataLimits {
    fn default() -> Self {
        Self {
            max_coordinate: 10_000.0,
            max_size: 100.0,
            max_speed: 100.0,
            max_accel: 100.0,
            max_yaw_rate: 100.0,
            max_yaw: 100.0,
            max_agent_dependence: 1_000.0,
        }
    }
}

/// The synthetic world.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    /// Fraction of clips in "General Driving"; the rest is split evenly over the 14 named
    /// scenario categories (paper §4.1: 30 % / 70 %).
    pub general_fraction: f64,
    /// Simulation steps per second (the recorded clip is always 10 Hz).
    pub sim_hz: usize,
    /// Seconds simulated before the recorded window starts, so traffic is settled.
    pub warmup_s: f64,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self { general_fraction: 0.3, sim_hz: 20, warmup_s: 2.0 }
    }
}

/// The two front pinhole cameras (wide 120° and telephoto 30° horizontal FOV, as in the paper).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// Render camera frames into clips (`false`: trajectories, agents and maps only — fast).
    pub enabled: bool,
    /// Image width (pixels).
    pub width: usize,
    /// Image height (pixels).
    pub height: usize,
    /// Frames per camera, 0.1 s apart, the last at t0 (paper: 4, at t0−0.3 … t0).
    pub frames: usize,
    /// Horizontal field of view of the wide camera (degrees).
    pub wide_hfov_deg: f64,
    /// Horizontal field of view of the telephoto camera (degrees).
    pub tele_hfov_deg: f64,
    /// Mounting height above ground (m).
    pub mount_height: f64,
    /// Mounting offset ahead of the rear axle (m).
    pub mount_forward: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            width: 64,
            height: 40,
            frames: 2,
            wide_hfov_deg: 120.0,
            tele_hfov_deg: 30.0,
            mount_height: 1.5,
            mount_forward: 1.8,
        }
    }
}

impl DataConfig {
    pub(super) fn validate(&self) -> Result<()> {
        let d = self;
        check(d.shard_size > 0, "data.shard_size", "must be > 0")?;
        check(d.train_clips + d.val_clips + d.test_clips > 0, "data.train_clips", "no clips requested")?;
        check(d.max_agents > 0, "data.max_agents", "must be > 0")?;
        let lim = &d.limits;
        for (key, v) in [
            ("data.limits.max_coordinate", lim.max_coordinate),
            ("data.limits.max_size", lim.max_size),
            ("data.limits.max_speed", lim.max_speed),
            ("data.limits.max_accel", lim.max_accel),
            ("data.limits.max_yaw_rate", lim.max_yaw_rate),
            ("data.limits.max_yaw", lim.max_yaw),
            ("data.limits.max_agent_dependence", lim.max_agent_dependence),
        ] {
            check(v > 0.0 && v.is_finite(), key, "must be a positive number")?;
        }
        Ok(())
    }
}

impl WorldConfig {
    pub(super) fn validate(&self) -> Result<()> {
        let w = self;
        check((0.0..=1.0).contains(&w.general_fraction), "world.general_fraction", "must be in [0, 1]")?;
        check(w.sim_hz >= 10 && w.sim_hz % 10 == 0, "world.sim_hz", "must be a multiple of 10")?;
        check(w.warmup_s >= 0.0, "world.warmup_s", "must be >= 0")
    }
}

impl CameraConfig {
    pub(super) fn validate(&self) -> Result<()> {
        let c = self;
        check(c.width >= 8 && c.height >= 8, "camera.width", "camera must be at least 8×8 pixels")?;
        check((1..=16).contains(&c.frames), "camera.frames", "must be in 1..=16")?;
        check(
            c.wide_hfov_deg > 1.0 && c.wide_hfov_deg < 170.0,
            "camera.wide_hfov_deg",
            "must be in (1, 170)",
        )?;
        check(c.tele_hfov_deg > 1.0 && c.tele_hfov_deg < 170.0, "camera.tele_hfov_deg", "must be in (1, 170)")
    }
}
