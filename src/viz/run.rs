//! `lcdrive viz eval`: the paper's Fig. 4 for an evaluated row — for a few clips per scenario,
//! the camera frames next to the BEV with the ground truth, the agents, every proposal branch of
//! the first sample and the final trajectories, from the trajectories the evaluator stored in
//! eval.json (`extras.trajectories`, `extras.proposals`).
use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{bail, Context, Result};

use super::bev::Trajectory;
use super::canvas::Canvas;
use super::picture::clip_picture;
use crate::data::clip::Scenario;
use crate::data::Dataset;
use crate::geometry::Pose2;

/// Final trajectory of the first sample, the other samples, and proposal branches.
const FINAL: [u8; 3] = [215, 30, 60];
const OTHER_FINALS: [u8; 3] = [240, 160, 175];
const BRANCHES: [[u8; 3]; 4] = [[240, 140, 0], [140, 60, 200], [0, 150, 200], [120, 120, 0]];

/// One clip's row as `viz eval` reads it.
#[derive(Debug, Clone)]
struct Shown {
    id: String,
    scenario: String,
    ade: f64,
    min_ade: f64,
    /// [sample][step] and [sample][branch][step].
    trajectories: Vec<Vec<Pose2>>,
    proposals: Vec<Vec<Vec<Pose2>>>,
}

pub(super) fn poses(v: &serde_json::Value) -> Option<Vec<Pose2>> {
    v.as_array()?
        .iter()
        .map(|p| {
            let a = p.as_array()?;
            Some(Pose2::new(a.first()?.as_f64()?, a.get(1)?.as_f64()?, a.get(2)?.as_f64()?))
        })
        .collect()
}

fn read_rows(path: &Path) -> Result<(String, Vec<Shown>)> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let planner = v.get("planner").and_then(|p| p.as_str()).unwrap_or("?").to_string();
    let clips = v
        .get("clips")
        .and_then(|c| c.as_array())
        .with_context(|| format!("{}: field `clips`: missing", path.display()))?;
    let mut rows = Vec::new();
    for (i, c) in clips.iter().enumerate() {
        let get = |k: &str| {
            c.get(k).with_context(|| format!("{}: clips[{i}]: field `{k}` missing", path.display()))
        };
        let ex = c.get("extras");
        let list =
            |k: &str| ex.and_then(|e| e.get(k)).and_then(|t| t.as_array()).cloned().unwrap_or_default();
        let bad =
            |k: &str| format!("{}: clips[{i}]: extras.{k}: expected lists of [x, y, yaw]", path.display());
        let trajectories = list("trajectories")
            .iter()
            .map(poses)
            .collect::<Option<Vec<_>>>()
            .with_context(|| bad("trajectories"))?;
        let proposals = list("proposals")
            .iter()
            .map(|s| s.as_array().and_then(|b| b.iter().map(poses).collect::<Option<Vec<_>>>()))
            .collect::<Option<Vec<_>>>()
            .with_context(|| bad("proposals"))?;
        rows.push(Shown {
            id: get("id")?.as_str().unwrap_or_default().to_string(),
            scenario: get("scenario")?.as_str().unwrap_or_default().to_string(),
            ade: get("ade")?.as_f64().unwrap_or(f64::NAN),
            min_ade: c.get("min_ade").and_then(|x| x.as_f64()).unwrap_or(f64::NAN),
            trajectories,
            proposals,
        });
    }
    Ok((planner, rows))
}

fn overlays(r: &Shown) -> Vec<Trajectory> {
    let mut o = Vec::new();
    for (k, t) in r.trajectories.iter().enumerate().skip(1) {
        let label = if k == 1 { format!("final, samples 2-{}", r.trajectories.len()) } else { String::new() };
        o.push(Trajectory { label, color: OTHER_FINALS, poses: t.clone() });
    }
    if let Some(branches) = r.proposals.first() {
        for (i, b) in branches.iter().enumerate() {
            o.push(Trajectory {
                label: format!("proposal branch {} (sample 1)", i + 1),
                color: BRANCHES[i % BRANCHES.len()],
                poses: b.clone(),
            });
        }
    }
    if let Some(t) = r.trajectories.first() {
        o.push(Trajectory { label: "final (sample 1)".into(), color: FINAL, poses: t.clone() });
    }
    o
}

pub(super) fn slug(s: &str) -> String {
    let mut out: String =
        s.chars().map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { '-' }).collect();
    while out.contains("--") {
        out = out.replace("--", "-");
    }
    out.trim_matches('-').to_string()
}

/// `lcdrive viz eval`: pictures of the first `per_scenario` clips of every scenario category in
/// the evaluation at `eval` (an eval.json, or a directory of shard eval.json files), with the
/// clips read from `data`. Writes `out/NN-<scenario>-<clip>.png` and `out/index.md`.
pub fn viz_run(
    eval: &Path,
    data: &Path,
    split: crate::data::Split,
    out: &Path,
    per_scenario: usize,
) -> Result<String> {
    let files = crate::eval::find_eval_files(&[eval.to_path_buf()])?;
    if files.is_empty() {
        bail!("{}: no eval.json", eval.display());
    }
    let mut planner = String::new();
    let mut rows = Vec::new();
    for f in &files {
        let (p, r) = read_rows(f)?;
        planner = p;
        rows.extend(r);
    }
    let mut picked: Vec<&Shown> = Vec::new();
    for sc in Scenario::ALL {
        picked.extend(rows.iter().filter(|r| r.scenario == sc.name()).take(per_scenario));
    }
    let ds = Dataset::open(data)?;
    let clips: HashMap<String, crate::data::Clip> =
        ds.load_split(split.name())?.into_iter().map(|c| (c.id.clone(), c)).collect();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut index = format!("# {planner}: {} clips ({per_scenario} per scenario)\n\n", picked.len());
    let mut written = 0;
    for (n, r) in picked.iter().enumerate() {
        let clip = clips.get(&r.id).with_context(|| {
            format!("{}: clip `{}` of {} is not in split `{split}`", data.display(), r.id, eval.display())
        })?;
        let pic = clip_picture(clip, &ds.manifest.camera_names, &overlays(r), false);
        let header = 18;
        let mut c = Canvas::new(pic.width, pic.height + header, [250, 250, 250]);
        let note = if r.trajectories.is_empty() { "  (no trajectories stored in eval.json)" } else { "" };
        let line = format!(
            "{planner}: ADE {:.2} m, minADE {:.2} m over {} samples{note}",
            r.ade,
            r.min_ade,
            r.trajectories.len()
        );
        c.text(8, 6, &line, 1, [30, 30, 34]);
        c.blit(&pic.pixels, pic.width, pic.height, 0, header, 1);
        let name = format!("{n:02}-{}-{}.png", slug(&r.scenario), slug(&r.id));
        c.write_png(&out.join(&name))?;
        let _ = writeln!(index, "- {} `{}`: ADE {:.3} m — ![{}]({name})", r.scenario, r.id, r.ade, r.id);
        written += 1;
    }
    crate::fsutil::atomic_write(&out.join("index.md"), index.as_bytes())?;
    Ok(format!("wrote {written} pictures and index.md to {}\n", out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slugs_and_overlays() {
        assert_eq!(slug("Vulnerable Road Users (VRU)"), "vulnerable-road-users-vru");
        let t: Vec<Pose2> = (1..=64).map(|i| Pose2::new(i as f64, 0.0, 0.0)).collect();
        let r = Shown {
            id: "c".into(),
            scenario: "Cut-In".into(),
            ade: 1.0,
            min_ade: 0.5,
            trajectories: vec![t.clone(); 3],
            proposals: vec![vec![t[..50].to_vec(), t[..50].to_vec()]; 3],
        };
        let o = overlays(&r);
        // Two other finals (one labelled), two branches of sample 1, then sample 1's final on top.
        assert_eq!(o.len(), 5);
        assert_eq!(o.last().unwrap().color, FINAL);
        assert_eq!(o.iter().filter(|x| x.label.is_empty()).count(), 1);
        assert_eq!(o[2].poses.len(), 50);
    }
}
