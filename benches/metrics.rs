//! Metric throughput (clips × samples per second) of lcdrive vs the shapely reference
//! (`scripts/metrics_ref.py --bench`) on the same clips and predictions, in one run. Also checks
//! that both agree on these clips.
//!
//!   cargo bench --bench metrics -- DATA_DIR [CLIPS]
use std::process::Command;
use std::time::Instant;

use lcdrive::config::{EgoConfig, EvalConfig};
use lcdrive::eval::export::Export;
use lcdrive::eval::planner::ConstantVelocity;
use lcdrive::eval::{evaluate, ClipTruth, Planner};
use rayon::prelude::*;

/// User + system CPU seconds of this process, all threads (Linux; `None` elsewhere): stays
/// meaningful when other jobs share the cores, unlike wall time.
fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0) // USER_HZ is 100 on Linux
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let dir = args.first().map(String::as_str).unwrap_or("data/demo");
    let n: usize = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(300);
    let mut clips = lcdrive::data::Dataset::open(dir.as_ref())?.load_split("val")?;
    clips.truncate(n);
    let ego = EgoConfig::default();
    let cfg = EvalConfig { samples: 6, batch_size: 64, ..Default::default() };
    let planner = ConstantVelocity;
    let mut rng = lcdrive::rng::rng_for(0, "bench", 0);
    let plans: Vec<_> =
        clips.iter().map(|c| planner.plan(c, cfg.samples, &mut rng)).collect::<Result<_, _>>()?;
    let samples = clips.len() * cfg.samples;
    // Best of 5 wall seconds, and mean process CPU seconds over the 5 runs (one run is a few
    // 10 ms CPU ticks).
    let run = |threads: usize| -> anyhow::Result<(f64, f64)> {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        let mut best = f64::INFINITY;
        let cpu_start = process_cpu_s();
        for _ in 0..5 {
            let t = Instant::now();
            let hits: usize = pool.install(|| {
                clips
                    .par_iter()
                    .zip(plans.par_iter())
                    .map(|(c, p)| {
                        let truth = ClipTruth::new(c, &ego);
                        p.trajectories
                            .iter()
                            .map(|tr| truth.sample(tr))
                            .filter(|m| m.coll_step.is_some())
                            .count()
                    })
                    .sum()
            });
            std::hint::black_box(hits);
            best = best.min(t.elapsed().as_secs_f64());
        }
        Ok((best, cpu_start.zip(process_cpu_s()).map_or(f64::NAN, |(a, b)| (b - a) / 5.0)))
    };
    let ((t1, c1), (t2, _)) = (run(1)?, run(2)?);
    println!(
        "lcdrive : {} clips × {} samples: 1 thread {t1:.4} s = {:.0} samples/s ({:.0} per CPU-s); 2 threads {t2:.4} s = {:.0} samples/s",
        clips.len(),
        cfg.samples,
        samples as f64 / t1,
        samples as f64 / c1,
        samples as f64 / t2
    );

    let mut export = Export::default();
    let ev = evaluate(&clips, &planner, &ego, &cfg, 0, Some(&mut export))?;
    let path = std::env::temp_dir().join("lcdrive_bench_export.json");
    export.write(&path, Some(&ev.overall))?;
    let py = std::env::var("LCDRIVE_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/metrics_ref.py");
    let bench = Command::new(&py).arg(script).arg("--export").arg(&path).args(["--bench", "3"]).output();
    match bench {
        Ok(o) if o.status.success() => {
            let v: serde_json::Value = serde_json::from_slice(&o.stdout)?;
            let s = v["seconds"].as_f64().unwrap_or(f64::NAN);
            let sc = v["cpu_seconds"].as_f64().unwrap_or(f64::NAN);
            println!(
                "shapely : {} samples: {s:.4} s = {:.0} samples/s ({:.0} per CPU-s; 1 thread, shapely {})",
                v["samples"],
                samples as f64 / s,
                samples as f64 / sc,
                v["shapely"]
            );
            println!(
                "speed-up: {:.0}x wall, {:.0}x per CPU-s (1 thread vs 1 thread); {:.0}x (2 threads, wall)",
                s / t1,
                sc / c1,
                s / t2
            );
        }
        Ok(o) => println!("shapely reference failed:\n{}", String::from_utf8_lossy(&o.stderr)),
        Err(e) => println!("shapely reference not run: {e}"),
    }
    let check = Command::new(&py).arg(script).arg("--export").arg(&path).output();
    if let Ok(o) = check {
        println!("agreement on these clips: {}", String::from_utf8_lossy(&o.stdout).trim());
    }
    let _ = std::fs::remove_file(&path);
    Ok(())
}
