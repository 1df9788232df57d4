//! Driving clips: the [`Clip`] type, its on-disk shards, and importers of outside formats.
pub mod clip;
/// Hand-made clips for tests and benches: built with `cfg(test)` or the `fixtures` feature
/// (which the integration tests and benches enable through the dev-dependency on this crate).
#[cfg(any(test, feature = "fixtures"))]
pub mod fixtures;
pub mod inspect;
pub mod loader;
pub mod shard;

pub use clip::{AgentClass, AgentTrack, CameraFrames, Clip, EgoDims, Scenario};
pub use shard::{Dataset, Manifest, ShardWriter};
