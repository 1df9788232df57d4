//! Driving clips: the [`Clip`] type, its on-disk shards, and importers of outside formats.
pub mod clip;
pub mod dependence;
/// Hand-made clips for tests and benches: built with `cfg(test)` or the `fixtures` feature
/// (which the integration tests and benches enable through the dev-dependency on this crate).
#[cfg(any(test, feature = "fixtures"))]
pub mod fixtures;
pub mod inspect;
pub mod loader;
pub mod shard;

pub use clip::{AgentClass, AgentTrack, CameraFrames, Clip, Scenario};
pub use dependence::{DependenceStats, DependenceTable};
pub use shard::{CameraShape, Dataset, Manifest, ShardWriter};

/// The dataset splits a command reads. Training and everything tuned read `train` and `val`;
/// `test` is held out for the final rows (`lcdrive reproduce` reports on it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    /// The split's name in `manifest.json` and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
