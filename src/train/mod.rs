//! Training: the optimiser, checkpoints, and the stage loops.
pub mod checkpoint;
