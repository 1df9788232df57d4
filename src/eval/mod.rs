//! Open-loop evaluation (paper §4.1): per-sample metrics, the sampling evaluator with its
//! `Planner` interface, reference baselines and model planners, the reasoning–action analysis
//! (App. B), the cross-check export, and the tables.
pub mod evaluate;
pub mod export;
pub mod metrics;
pub mod model;
pub mod planner;
pub mod reasoning;
pub mod report;

pub use evaluate::{evaluate, evaluate_at, ClipMetrics, Evaluation, Summary};
pub use metrics::{ClipTruth, SampleMetrics};
pub use planner::{Plan, Planner};
