//! Codebook fit time, final inertia and val reconstruction error vs scikit-learn KMeans on the
//! same training Δ-poses, same k, same iteration budget (tol 0, k-means++ init), 2 threads each,
//! in one run. Ours keeps code 0 fixed at zero motion (k − 1 free centres); sklearn's k are all free.
//!
//!   cargo bench --bench codebook -- DATA_DIR [K] [ITERS] [SEED]
//!
//! Needs python3 (`LCDRIVE_PYTHON`) with scikit-learn + threadpoolctl for the reference half
//! (reported as not run otherwise).
use std::process::Command;
use std::time::Instant;

use lcdrive::codebook::{npy_bytes, training_deltas, Codebook, ReconReport};
use lcdrive::config::CodebookConfig;
use lcdrive::geometry::Pose2;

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
    let k: usize = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(1024);
    let iters: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(50);
    let seed: u64 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(0);
    let ds = lcdrive::data::Dataset::open(dir.as_ref())?;
    let clips = ds.load_split("train")?;
    let val = ds.load_split("val")?;
    let deltas = training_deltas(&clips);
    let cfg = CodebookConfig { k, max_iters: iters, tol: 0.0, ..CodebookConfig::default() };
    let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build()?;
    let (t, cpu0) = (Instant::now(), process_cpu_s());
    let cb = pool.install(|| Codebook::fit(&deltas, &cfg, seed))?;
    let secs = t.elapsed().as_secs_f64();
    let cpu = cpu0.zip(process_cpu_s()).map_or(f64::NAN, |(a, b)| b - a);
    let dead = cb.meta.counts.iter().filter(|&&c| c == 0).count();
    println!(
        "lcdrive : {} points, k {k}, {:.3} s wall, {cpu:.2} CPU-s, inertia {:.6e}, {} iterations, {dead} dead codes (2 threads)",
        deltas.len(),
        secs,
        cb.meta.inertia,
        cb.meta.iterations
    );
    let rec = |r: &ReconReport| {
        format!(
            "val recon ADE {:.4} m, FDE {:.4} m, max {:.4} m, codes used {}",
            r.ade, r.fde, r.max_error, r.codes_used
        )
    };
    println!("lcdrive : {}", rec(&ReconReport::compute(&cb, &val)));
    let s = cfg.yaw_scale;
    let scaled: Vec<[f64; 3]> = deltas.iter().map(|d| [d[0], d[1], d[2] * s]).collect();
    let npy = std::env::temp_dir().join("lcdrive_bench_points.npy");
    std::fs::write(&npy, npy_bytes(&scaled))?;
    let py = std::env::var("LCDRIVE_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/kmeans_ref.py");
    let out = Command::new(py)
        .arg(script)
        .args(["--points", npy.to_str().unwrap(), "--k", &k.to_string(), "--iters", &iters.to_string()])
        .args(["--threads", "2", "--seed", &seed.to_string()])
        .env("OMP_NUM_THREADS", "2")
        .output();
    match out {
        Ok(o) if o.status.success() => {
            let v: serde_json::Value = serde_json::from_slice(&o.stdout)?;
            let f = |key: &str| v[key].as_f64().unwrap_or(f64::NAN);
            let (rs, rc, ri) = (f("seconds"), f("cpu_seconds"), f("inertia"));
            println!(
                "sklearn : {} points, k {k}, {rs:.3} s wall, {rc:.2} CPU-s, inertia {ri:.6e}, {} iterations, {} dead codes (2 threads, sklearn {})",
                v["points"], v["iterations"], v["dead_codes"], v["sklearn"]
            );
            println!(
                "speed-up {:.2}x wall, {:.2}x CPU; inertia ratio lcdrive/sklearn {:.4}",
                rs / secs,
                rc / cpu,
                cb.meta.inertia / ri
            );
            // sklearn's centres as a codebook (same yaw scale, no fixed zero code) through the same
            // closed-loop encoder.
            let deltas = v["centres"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|c| {
                            let c: Vec<f64> = c.as_array()?.iter().filter_map(|x| x.as_f64()).collect();
                            (c.len() == 3).then(|| Pose2::new(c[0], c[1], c[2] / s))
                        })
                        .collect::<Vec<_>>()
                })
                .unwrap_or_default();
            anyhow::ensure!(deltas.len() == k, "sklearn returned {} centres, expected {k}", deltas.len());
            let sk = Codebook { deltas, meta: cb.meta.clone() };
            println!("sklearn : {}", rec(&ReconReport::compute(&sk, &val)));
        }
        Ok(o) => println!("sklearn reference failed:\n{}", String::from_utf8_lossy(&o.stderr)),
        Err(e) => println!("sklearn reference not run: {e}"),
    }
    let _ = std::fs::remove_file(&npy);
    Ok(())
}
