//! Driving clips: the [`Clip`] type, its on-disk shards, and importers of outside formats.
pub mod clip;
pub mod fixtures;
pub mod inspect;
pub mod loader;
pub mod shard;

pub use clip::{AgentClass, AgentTrack, CameraFrames, Clip, EgoDims, Scenario};
pub use shard::{Dataset, Manifest, ShardWriter};
