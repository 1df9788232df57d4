//! Pictures (PNG): camera views, BEV plots of clips with overlaid trajectories, closed-loop
//! rollouts as BEV strips.
pub mod bev;
pub mod canvas;
pub mod picture;
pub mod png_io;
pub mod run;
pub mod sim;

pub use bev::{bev_plot, BevFrame, Trajectory};
pub use canvas::Canvas;
pub use picture::{clip_picture, viz_clip};
pub use png_io::{decode_png, encode_png, write_png};
pub use run::viz_run;
pub use sim::viz_sim;
