//! Open-loop evaluation (paper §4.1): per-sample metrics, the sampling evaluator with its
//! `Planner` interface and reference baselines, the cross-check export, and the tables.
pub mod evaluate;
pub mod export;
pub mod metrics;
pub mod planner;
pub mod report;

pub use evaluate::{evaluate, ClipMetrics, Evaluation, Summary};
pub use metrics::{ClipTruth, SampleMetrics};
pub use planner::{Plan, Planner};
