//! The embedded synthetic driving benchmark: road layouts, agents, scenario scripts for the 15
//! categories, the reactive expert ego, and the camera rasterizer. `lcdrive data synth` steps it
//! and records clips.
pub mod agents;
pub mod checks;
pub mod ego;
pub mod render;
pub mod road;
pub mod scenarios;
pub mod scene;
pub mod sim;
pub mod synth;
