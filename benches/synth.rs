//! Synthesis throughput of `lcdrive data synth` (simulation + rendering + shard writing) in clips/s,
//! on rayon pools of 1 and 2 threads, at the tiny config's camera (32×20, 1 frame) and at the
//! paper's 320×512 with 4 frames.
//!
//! cargo bench --bench synth
//!
//! Prints wall-clock clips/s and clips per CPU-second of the whole process (from
//! /proc/self/stat), which stays meaningful when other jobs share the cores.
use std::time::Instant;

use lcdrive::config::Config;

/// User + system CPU seconds of this process, all threads (Linux; `None` elsewhere).
fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0) // USER_HZ is 100 on Linux
}

fn main() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let tiny = Config::load(Some(&root.join("configs/tiny.toml")), &[]).expect("tiny config");
    let cases: [(&str, usize, Vec<String>); 3] = [
        ("no cameras", 400, vec!["camera.enabled=false".into()]),
        ("tiny 32x20x1", 400, vec![]),
        (
            "512x320x4",
            40,
            ["camera.width=512", "camera.height=320", "camera.frames=4"].map(String::from).to_vec(),
        ),
    ];
    for (label, n, sets) in cases {
        let mut sets = sets;
        sets.push(format!("data.train_clips={n}"));
        sets.push("data.val_clips=0".into());
        let cfg = Config::load(Some(&root.join("configs/tiny.toml")), &sets).expect("config");
        assert_eq!(cfg.data.shard_size, tiny.data.shard_size);
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
            let dir = tempfile::tempdir().expect("tempdir");
            let (t, cpu0) = (Instant::now(), process_cpu_s());
            pool.install(|| lcdrive::world::synth::synth(&cfg, dir.path())).expect("synth");
            let s = t.elapsed().as_secs_f64();
            let cpu = cpu0.zip(process_cpu_s()).map(|(a, b)| b - a).filter(|&c| c > 0.0);
            println!(
                "synth {label:<13} {threads} thread(s): {:>7.1} clips/s wall ({:.1} ms/clip), {} clips/CPU-s  [{n} clips]",
                n as f64 / s,
                1e3 * s / n as f64,
                cpu.map_or("n/a".into(), |c| format!("{:.1}", n as f64 / c)),
            );
        }
    }
}
