//! `lcdrive data inspect`: counts per split and scenario and the distribution of agent
//! dependence, validating every shard and clip.
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::Result;

use super::dependence::DependenceTable;
use super::shard::Dataset;
use super::Scenario;
use crate::config::DataLimits;

/// Read every shard of every split (verifying checksums, every tensor, and every value against
/// `limits`) and summarise. The agent-dependence table is computed from the clips, counting
/// those above `threshold_m` as interactive.
pub fn inspect(dir: &Path, limits: &DataLimits, threshold_m: f64) -> Result<String> {
    let ds = Dataset::open_with(dir, limits)?;
    let m = &ds.manifest;
    let mut out = String::new();
    writeln!(
        out,
        "dataset {} (format v{}, generator {}, seed {})",
        dir.display(),
        m.format_version,
        m.generator,
        m.seed
    )?;
    writeln!(out, "cameras: {}", m.camera_names.join(", "))?;
    // train, val, test first (in that order), then any other split a converter wrote.
    let rank = |name: &str| ["train", "val", "test"].iter().position(|s| *s == name).unwrap_or(3);
    let mut splits: Vec<_> = m.splits.iter().collect();
    splits.sort_by_key(|(name, _)| rank(name));
    for (split, info) in splits {
        let clips = ds.load_split(split)?;
        let mut per: BTreeMap<usize, usize> = BTreeMap::new();
        let (mut agents, mut with_map, mut with_cam, mut with_text) = (0usize, 0usize, 0usize, 0usize);
        let mut cam_shape = None;
        for c in &clips {
            *per.entry(c.scenario.index()).or_default() += 1;
            agents += c.agents.len();
            with_map += c.map.is_some() as usize;
            with_text += c.rationale.as_deref().is_some_and(|t| !t.is_empty()) as usize;
            if let Some(cam) = &c.cameras {
                with_cam += 1;
                cam_shape = Some((cam.cameras, cam.frames, cam.height, cam.width));
            }
        }
        writeln!(
            out,
            "\nsplit {split}: {} clips in {} shards — all validated",
            clips.len(),
            info.shards.len()
        )?;
        let n = clips.len().max(1) as f64;
        writeln!(
            out,
            "  agents/clip {:.1}; map {with_map}/{}; cameras {with_cam}/{}{}; rationale {with_text}/{}",
            agents as f64 / n,
            clips.len(),
            clips.len(),
            cam_shape.map(|(c, f, h, w)| format!(" ({c} cams × {f} frames × {h}×{w})")).unwrap_or_default(),
            clips.len()
        )?;
        for (i, cnt) in per {
            writeln!(
                out,
                "  {:<32} {:>6} ({:>5.1} %)",
                Scenario::ALL[i].name(),
                cnt,
                100.0 * cnt as f64 / n
            )?;
        }
        match DependenceTable::of(&clips, threshold_m) {
            Some(t) => out.push_str(&t.render()),
            None => writeln!(
                out,
                "  agent dependence: unknown for all {} clips (data without a simulator)",
                clips.len()
            )?,
        }
    }
    Ok(out)
}
