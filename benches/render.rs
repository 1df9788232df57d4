//! Camera rasterizer throughput: frames/s of `render_camera` on the hand-built demo scene
//! (3-lane road, crossing, 5 objects, 1 light), one thread, each camera.
//!
//! cargo bench --bench render
//!
//! Prints wall-clock frames/s and frames per CPU-second of this thread (from
//! /proc/thread-self/stat), which stays meaningful when other jobs share the cores.
use std::time::Instant;

use lcdrive::config::CameraConfig;
use lcdrive::geometry::Pose2;
use lcdrive::world::render::{camera_for, demo_scene, render_camera};
use lcdrive::world::scene::CameraKind;

/// User + system CPU seconds of the calling thread (Linux; `None` elsewhere).
fn thread_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0) // USER_HZ is 100 on Linux
}

fn main() {
    let scene = demo_scene();
    for (w, h, frames) in [(64usize, 40usize, 20_000usize), (512, 320, 600)] {
        let cfg = CameraConfig { width: w, height: h, ..Default::default() };
        for kind in CameraKind::ALL {
            // The ego drives forward 0.5 m per frame so every frame differs.
            let cams: Vec<_> = (0..frames)
                .map(|i| camera_for(kind, Pose2::new(0.5 * (i % 40) as f64, 0.0, 0.0), &cfg))
                .collect();
            let mut sink = 0u64;
            let (t, cpu0) = (Instant::now(), thread_cpu_s());
            for cam in &cams {
                sink += render_camera(&scene, cam)[w * h * 3 / 2] as u64;
            }
            let s = t.elapsed().as_secs_f64();
            let cpu = cpu0.zip(thread_cpu_s()).map(|(a, b)| b - a).filter(|&c| c > 0.0);
            println!(
                "render {w}x{h} {:<24} {:>7.0} frames/s wall ({:.3} ms/frame), {} frames/CPU-s  [checksum {sink}]",
                kind.name(),
                frames as f64 / s,
                1e3 * s / frames as f64,
                cpu.map_or("n/a".into(), |c| format!("{:.0}", frames as f64 / c)),
            );
        }
    }
}
