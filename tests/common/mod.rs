//! What the end-to-end tests share: the toy training dataset (24 train / 8 val clips with cameras
//! whose pixels depend on the motion, and a rationale per clip, for Text CoT), the evaluation
//! dataset, and running the built binary.
use std::path::Path;
use std::process::Command;

use lcdrive::data::fixtures::toy_clip;
use lcdrive::data::{Clip, Manifest, ShardWriter};

#[allow(dead_code)]
pub fn clips(prefix: &str, n: usize) -> Vec<Clip> {
    (0..n)
        .map(|i| {
            let speed = 2.0 + (i % 7) as f32 * 1.5;
            let yaw_rate = ((i % 5) as f32 - 2.0) * 0.05;
            let mut c = toy_clip(&format!("{prefix}{i}"), speed, yaw_rate, Some((1, 20, 32)));
            // Make the pictures depend on the motion so there is something to learn from them.
            if let Some(cam) = c.cameras.as_mut() {
                for (k, p) in cam.pixels.iter_mut().enumerate() {
                    *p = ((k as f32 * 0.37 + speed * 20.0 + yaw_rate * 300.0) as u32 % 256) as u8;
                }
            }
            let side = if yaw_rate > 0.0 { "left" } else { "right" };
            c.rationale = Some(if yaw_rate == 0.0 {
                format!("lane ahead is clear, keep lane at about {speed:.0} m/s")
            } else {
                format!("road curves {side} ahead, follow it at about {speed:.0} m/s")
            });
            c
        })
        .collect()
}

/// Train and val shards plus a manifest under `dir`.
#[allow(dead_code)]
pub fn dataset(dir: &Path) {
    let mut m = Manifest::new("test", 0, serde_json::json!({}), vec!["wide".into(), "tele".into()]);
    for (split, n) in [("train", 24), ("val", 8)] {
        let mut w = ShardWriter::new(dir, split);
        w.write(&clips(split, n)).unwrap();
        let (s, info) = w.finish();
        m.splits.insert(s, info);
    }
    m.write(dir).unwrap();
}

/// Every value of `key` in the run's metrics.jsonl, in order.
#[allow(dead_code)]
pub fn losses(run: &Path, key: &str) -> Vec<f64> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap().get(key).and_then(|v| v.as_f64())
        })
        .collect()
}

/// 40 train / 12 val toy clips without cameras (a quarter without a map), 3 scenarios: what the
/// binary's codebook and evaluation tests run on.
#[allow(dead_code)]
pub fn eval_dataset(dir: &Path) {
    let mut m = Manifest::new("test", 0, serde_json::json!({}), vec![]);
    for (split, n) in [("train", 40), ("val", 12)] {
        let clips: Vec<_> = (0..n)
            .map(|i| {
                let mut c = toy_clip(
                    &format!("{split}{i}"),
                    2.0 + (i % 7) as f32 * 2.0,
                    (i % 5) as f32 * 0.04 - 0.08,
                    None,
                );
                if i % 4 == 0 {
                    c.map = None;
                }
                c.scenario = lcdrive::data::Scenario::ALL[i % 3];
                c
            })
            .collect();
        let mut w = ShardWriter::new(dir, split);
        for ch in clips.chunks(8) {
            w.write(ch).unwrap();
        }
        let (s, info) = w.finish();
        m.splits.insert(s, info);
    }
    m.write(dir).unwrap();
}

/// Run the built binary.
#[allow(dead_code)]
pub fn lcdrive(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_lcdrive")).args(args).output().unwrap()
}

/// Run the built binary and require success; its stdout.
#[allow(dead_code)]
pub fn ok(args: &[&str]) -> String {
    let o = lcdrive(args);
    let (out, err) = (String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "lcdrive {args:?} failed:\n{out}\n{err}");
    out.into_owned()
}

/// Every file under `dir` whose name passes `keep`: path relative to `dir` → full path.
#[allow(dead_code)]
pub fn files_where(
    dir: &Path,
    keep: &dyn Fn(&str) -> bool,
) -> std::collections::BTreeMap<std::path::PathBuf, std::path::PathBuf> {
    let mut out = std::collections::BTreeMap::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                todo.push(p);
            } else if keep(&p.file_name().unwrap().to_string_lossy()) {
                out.insert(p.strip_prefix(dir).unwrap().to_path_buf(), p);
            }
        }
    }
    out
}

/// Every file under `dir` with its bytes, by path relative to `dir`.
#[allow(dead_code)]
pub fn file_bytes(dir: &Path) -> std::collections::BTreeMap<std::path::PathBuf, Vec<u8>> {
    files_where(dir, &|_| true).into_iter().map(|(k, p)| (k, std::fs::read(p).unwrap())).collect()
}
