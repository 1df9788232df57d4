//! `lcdrive eval --export FILE`: clips, predictions and this crate's per-sample metrics as JSON,
//! the input of the independent shapely implementation in `scripts/metrics_ref.py`.
//!
//! Every number is written with serde_json's shortest round-trip form, so Python reads exactly
//! the f64 values Rust computed with. Per clip, `samples` are the planner's trajectories and, for
//! planners with proposals, `proposals` `[sample][branch][step][x, y, yaw]`;
//! `lcdrive predictions from-export` turns the file into a predictions file
//! ([`super::predictions`]) that `--planner file` scores to the same numbers.
use std::path::Path;

use anyhow::Result;
use serde_json::{json, Value};

use super::metrics::SampleMetrics;
use super::planner::Plan;
use crate::config::EgoBox;
use crate::data::clip::Clip;

pub const FORMAT: &str = "lcdrive-metrics-export/1";

#[derive(Debug, Default)]
pub struct Export {
    planner: Option<String>,
    clips: Vec<Value>,
}

impl Export {
    /// Record the planner's name (the evaluator does; `null` in the file otherwise).
    pub fn set_planner(&mut self, name: &str) {
        self.planner = Some(name.to_string());
    }

    /// Add a clip scored with the ego box `ego`.
    pub fn push(&mut self, clip: &Clip, plan: &Plan, s: &[SampleMetrics], ego: &EgoBox) {
        let agents: Vec<Value> = clip
            .agents
            .iter()
            .map(|a| {
                json!({
                    "valid": a.valid,
                    "boxes": a.states.iter().map(|r| [r[0] as f64, r[1] as f64, r[2] as f64, r[3] as f64, r[4] as f64]).collect::<Vec<_>>(),
                })
            })
            .collect();
        let ring = |r: &Vec<(f64, f64)>| r.iter().map(|&(x, y)| [x, y]).collect::<Vec<_>>();
        let map = clip.map.as_ref().map(|m| {
            m.polygons
                .iter()
                .map(|p| json!({"exterior": ring(&p.exterior), "holes": p.holes.iter().map(ring).collect::<Vec<_>>()}))
                .collect::<Vec<_>>()
        });
        let traj = |t: &[crate::geometry::Pose2]| t.iter().map(|p| [p.x, p.y, p.yaw]).collect::<Vec<_>>();
        let mut v = json!({
            "id": clip.id,
            "scenario": clip.scenario.name(),
            "ego": {"length": ego.length, "width": ego.width, "rear_axle_to_center": ego.rear_axle_to_center},
            "gt": traj(&clip.future_poses()),
            "agents": agents,
            "map": map,
            "samples": plan.trajectories.iter().map(|t| traj(t)).collect::<Vec<_>>(),
            "rust": {
                "ade": s.iter().map(|m| m.ade).collect::<Vec<_>>(),
                "fde": s.iter().map(|m| m.fde).collect::<Vec<_>>(),
                "corner_dist": s.iter().map(|m| m.corner_dist).collect::<Vec<_>>(),
                "offroad_step": s.iter().map(|m| m.offroad_step).collect::<Vec<_>>(),
                "coll_step": s.iter().map(|m| m.coll_step).collect::<Vec<_>>(),
            },
        });
        if !plan.proposals.is_empty() {
            v["proposals"] = json!(plan
                .proposals
                .iter()
                .map(|sample| sample.iter().map(|b| traj(b)).collect::<Vec<_>>())
                .collect::<Vec<_>>());
        }
        self.clips.push(v);
    }

    pub fn len(&self) -> usize {
        self.clips.len()
    }

    pub fn is_empty(&self) -> bool {
        self.clips.is_empty()
    }

    /// Write the export, with `overall` (this crate's summary) for the reference to compare.
    pub fn write(&self, path: &Path, overall: Option<&super::Summary>) -> Result<()> {
        let v = json!({
            "format": FORMAT,
            "planner": self.planner,
            "t0_step": crate::data::clip::T0,
            "windows": [super::metrics::WINDOW_2_5, super::metrics::WINDOW_5_0],
            "overall": overall,
            "clips": self.clips,
        });
        crate::fsutil::atomic_write(path, serde_json::to_string(&v)?.as_bytes())
    }
}
