//! The embedded synthetic driving benchmark: road layouts, agents, scenario scripts for the 15
//! categories, the reactive expert ego, and the camera rasterizer. `lcdrive data synth` steps it
//! and records clips.
pub mod render;
pub mod scene;
