//! Model parts: the VLA, its token layouts, and (issue #4) the ViT and Qwen3-style decoder.
pub mod inputs;
pub mod sequence;
