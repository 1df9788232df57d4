//! Camera rasterizer throughput: frames/s of `render_camera` on the hand-built demo scene
//! (3-lane road, crossing, 5 objects, 1 light), single thread, both cameras.
//!
//! cargo bench --bench render
use std::time::Instant;

use lcdrive::config::CameraConfig;
use lcdrive::geometry::Pose2;
use lcdrive::world::render::{camera_for, demo_scene, render_camera};
use lcdrive::world::scene::CameraKind;

fn main() {
    let scene = demo_scene();
    for (w, h, frames) in [(64usize, 40usize, 20_000usize), (512, 320, 400)] {
        let cfg = CameraConfig { width: w, height: h, ..Default::default() };
        for kind in CameraKind::ALL {
            // The ego drives forward 0.5 m per frame so every frame differs.
            let cams: Vec<_> = (0..frames)
                .map(|i| camera_for(kind, Pose2::new(0.5 * (i % 40) as f64, 0.0, 0.0), &cfg))
                .collect();
            let mut sink = 0u64;
            let t = Instant::now();
            for cam in &cams {
                sink += render_camera(&scene, cam)[w * h * 3 / 2] as u64;
            }
            let s = t.elapsed().as_secs_f64();
            println!(
                "render {w}x{h} {:<24} {:>9.0} frames/s  ({:.3} ms/frame, checksum {sink})",
                kind.name(),
                frames as f64 / s,
                1e3 * s / frames as f64
            );
        }
    }
}
