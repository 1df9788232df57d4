//! Pictures (PNG): camera views, BEV plots.
pub mod png_io;

pub use png_io::{decode_png, encode_png, write_png};
