//! `lcdrive report`: merge eval.json files into `RESULTS.md` (the paper's Table 1 and Table 2,
//! the App.-B reasoning analysis, the App.-C inference cost and (K, B) efficiency curve) with the
//! config and seed of every row, a claims check written from the numbers, and PNG figures.
//!
//! Inputs are read as a file format, not as this build's structs: fields a file lacks (an older
//! evaluator, a baseline planner) are simply absent from the report. Files of one evaluation split
//! by `eval --shard i/n` are merged back into one (rows ordered by clip index, every summary
//! recomputed from the per-clip rows); evaluations of the same row from different training seeds
//! become that row's seeds and are reported as mean ± s.d.
pub mod bootstrap;
pub mod claims;
pub mod closed_loop;
pub mod curves;
pub mod headroom;
pub mod input;
pub mod markdown;
pub mod plot;
#[cfg(test)]
mod tests;
pub mod usage;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

pub use input::{EvalInput, Member};

use crate::config::LwmSource;
use crate::eval::find_eval_files;
use crate::eval::model::Ablation;
use crate::model::sequence::Variant;

/// Which row of the report an evaluation belongs to.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub enum RowKind {
    /// A planner without a model (gt, codebook-gt, constant-velocity): keyed by its name.
    Reference(String),
    /// A trained model: variant, RL (stage 2), the LWM source at evaluation, (K, B) of latent
    /// rows, its training budget (optimiser steps along its chain of runs), and the usage
    /// ablation it was evaluated under (`None`: its own reasoning; ablated rows are only in
    /// [`usage`]).
    Model {
        variant: VariantKey,
        rl: bool,
        gt_lwm: bool,
        k: usize,
        b: usize,
        steps: u64,
        ablation: Option<Ablation>,
    },
    /// A privileged reference planner (no camera, ground-truth inputs): whether it reads the
    /// agents, and its training steps.
    Privileged { agents: bool, steps: u64 },
}

/// [`Variant`] with an order (Table 1's) for sorting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum VariantKey {
    Lwm0,
    Latent,
    None,
    Text,
    /// Text CoT taught rationales of only what is observable at t0 (`text.rationale`).
    TextObservable,
}

impl From<Variant> for VariantKey {
    fn from(v: Variant) -> Self {
        match v {
            Variant::None => VariantKey::None,
            Variant::Lwm0 => VariantKey::Lwm0,
            Variant::Latent => VariantKey::Latent,
            Variant::Text => VariantKey::Text,
        }
    }
}

/// The rows of the paper's Table 1, in its order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Table1Row {
    Lwm0Star,
    Lwm0StarRl,
    LatentStar,
    LatentStarRl,
    None,
    TextCot,
    Latent,
    LcDrive,
    /// The baselines (None, LWM0-only*, Text CoT) trained for as many steps as the latent rows
    /// (Stage 0 + Stage 1): the rows the claims compare against. Not in the paper.
    NoneMatched,
    Lwm0StarMatched,
    TextCotMatched,
    /// None trained on as many decoder tokens as Latent CoT (first seed): the second view of a
    /// matched budget. Not in the paper.
    NoneTokensMatched,
    /// Text CoT at the matched budget, its rationales only what each clip shows at t0. Not in
    /// the paper.
    TextCotObservable,
}

impl Table1Row {
    pub const ALL: [Table1Row; 13] = [
        Table1Row::Lwm0Star,
        Table1Row::Lwm0StarMatched,
        Table1Row::Lwm0StarRl,
        Table1Row::LatentStar,
        Table1Row::LatentStarRl,
        Table1Row::None,
        Table1Row::NoneMatched,
        Table1Row::NoneTokensMatched,
        Table1Row::TextCot,
        Table1Row::TextCotMatched,
        Table1Row::TextCotObservable,
        Table1Row::Latent,
        Table1Row::LcDrive,
    ];

    /// (Reason label, GT LWM, RL) as in the paper.
    pub fn label(self) -> (&'static str, bool, bool) {
        match self {
            Table1Row::Lwm0Star => ("LWM0-only*", true, false),
            Table1Row::Lwm0StarRl => ("LWM0-only*", true, true),
            Table1Row::LatentStar => ("Latent CoT*", true, false),
            Table1Row::LatentStarRl => ("Latent CoT*", true, true),
            Table1Row::None => ("∅ (None)", false, false),
            Table1Row::TextCot => ("Text CoT", false, false),
            Table1Row::Latent => ("Latent CoT", false, false),
            Table1Row::LcDrive => ("**Latent CoT (LCDrive)**", false, true),
            Table1Row::NoneMatched => ("∅ (None), matched steps", false, false),
            Table1Row::NoneTokensMatched => ("∅ (None), matched tokens", false, false),
            Table1Row::Lwm0StarMatched => ("LWM0-only*, matched steps", true, false),
            Table1Row::TextCotMatched => ("Text CoT, matched steps", false, false),
            Table1Row::TextCotObservable => ("Text CoT, observable rationales, matched steps", false, false),
        }
    }

    /// A short name for prose (claims, figure legends).
    pub fn short(self) -> &'static str {
        match self {
            Table1Row::Lwm0Star => "LWM0-only*",
            Table1Row::Lwm0StarRl => "LWM0-only* + RL",
            Table1Row::LatentStar => "Latent CoT*",
            Table1Row::LatentStarRl => "Latent CoT* + RL",
            Table1Row::None => "None",
            Table1Row::TextCot => "Text CoT",
            Table1Row::Latent => "Latent CoT",
            Table1Row::LcDrive => "LCDrive",
            Table1Row::NoneMatched => "None (matched)",
            Table1Row::NoneTokensMatched => "None (matched tokens)",
            Table1Row::Lwm0StarMatched => "LWM0-only* (matched)",
            Table1Row::TextCotMatched => "Text CoT (matched)",
            Table1Row::TextCotObservable => "Text CoT (observable)",
        }
    }

    /// The paper's Table 1 ADE (PhysicalAI-AV), for side-by-side reading only.
    pub fn paper_ade(self) -> Option<f64> {
        Some(match self {
            Table1Row::Lwm0Star => 1.393,
            Table1Row::Lwm0StarRl => 1.397,
            Table1Row::LatentStar => 1.268,
            Table1Row::LatentStarRl => 1.197,
            Table1Row::None => 1.762,
            Table1Row::TextCot => 1.650,
            Table1Row::Latent => 1.668,
            Table1Row::LcDrive => 1.626,
            Table1Row::NoneMatched | Table1Row::NoneTokensMatched => 1.762,
            Table1Row::Lwm0StarMatched => 1.393,
            Table1Row::TextCotMatched => 1.650,
            Table1Row::TextCotObservable => return None,
        })
    }

    /// (variant, RL, GT LWM, K, B) of this row's evaluations, given the main (K, B).
    fn key(self, main_kb: (usize, usize)) -> (VariantKey, bool, bool, usize, usize) {
        let (k, b) = main_kb;
        match self {
            Table1Row::Lwm0Star | Table1Row::Lwm0StarMatched => (VariantKey::Lwm0, false, true, 0, 0),
            Table1Row::Lwm0StarRl => (VariantKey::Lwm0, true, true, 0, 0),
            Table1Row::LatentStar => (VariantKey::Latent, false, true, k, b),
            Table1Row::LatentStarRl => (VariantKey::Latent, true, true, k, b),
            Table1Row::None | Table1Row::NoneMatched | Table1Row::NoneTokensMatched => {
                (VariantKey::None, false, false, 0, 0)
            }
            Table1Row::TextCot | Table1Row::TextCotMatched => (VariantKey::Text, false, false, 0, 0),
            Table1Row::TextCotObservable => (VariantKey::TextObservable, false, false, 0, 0),
            Table1Row::Latent => (VariantKey::Latent, false, false, k, b),
            Table1Row::LcDrive => (VariantKey::Latent, true, false, k, b),
        }
    }

    fn matched(self) -> bool {
        matches!(self, Table1Row::NoneMatched | Table1Row::Lwm0StarMatched | Table1Row::TextCotMatched)
    }
}

impl RowKind {
    pub fn of(m: &Member) -> RowKind {
        if let (None, Some(p)) = (&m.model, &m.privileged) {
            return RowKind::Privileged { agents: p.inputs.agents(), steps: p.step };
        }
        match &m.model {
            None => RowKind::Reference(m.planner.clone()),
            Some(mi) => {
                let latent = mi.variant == Variant::Latent;
                let observable = mi.rationale == Some(crate::config::RationaleSource::Observable);
                RowKind::Model {
                    variant: if observable { VariantKey::TextObservable } else { mi.variant.into() },
                    rl: mi.rl,
                    gt_lwm: mi.lwm == Some(LwmSource::Gt),
                    k: if latent { mi.k } else { 0 },
                    b: if latent { mi.b } else { 0 },
                    steps: mi.train_steps.unwrap_or(mi.step),
                    ablation: mi.ablation,
                }
            }
        }
    }

    /// A label for rows outside Table 1 (e.g. `latent* K=1 B=2`).
    pub fn label(&self) -> String {
        match self {
            RowKind::Reference(n) => n.clone(),
            RowKind::Privileged { agents, steps } => {
                let inputs = if *agents { "ego + agents" } else { "ego" };
                format!("privileged ({inputs}, {steps} steps)")
            }
            RowKind::Model { variant, rl, gt_lwm, k, b, steps, ablation } => {
                let v = match variant {
                    VariantKey::Lwm0 => "lwm0",
                    VariantKey::Latent => "latent",
                    VariantKey::None => "none",
                    VariantKey::Text => "text",
                    VariantKey::TextObservable => "text (observable)",
                };
                let star = if *gt_lwm { "*" } else { "" };
                let kb = if *k > 0 { format!(" K={k} B={b}") } else { String::new() };
                let rl = if *rl { " + RL" } else { "" };
                let ab = ablation.map(|a| format!(", ablated: {}", a.name())).unwrap_or_default();
                format!("{v}{star}{kb}{rl} ({steps} steps){ab}")
            }
        }
    }
}

/// Mean and spread of one number over a row's seeds.
#[derive(Debug, Clone, PartialEq)]
pub struct Stat {
    pub values: Vec<f64>,
}

impl Stat {
    pub fn n(&self) -> usize {
        self.values.len()
    }
    pub fn mean(&self) -> f64 {
        self.values.iter().sum::<f64>() / self.values.len().max(1) as f64
    }
    /// Sample standard deviation; `None` with fewer than two seeds.
    pub fn sd(&self) -> Option<f64> {
        let n = self.values.len();
        (n >= 2).then(|| {
            let m = self.mean();
            (self.values.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        })
    }
    /// `1.234` or `1.234 ± 0.010`.
    pub fn fmt(&self, prec: usize) -> String {
        match self.sd() {
            Some(sd) => format!("{:.p$} ± {:.p$}", self.mean(), sd, p = prec),
            None => format!("{:.p$}", self.mean(), p = prec),
        }
    }
}

/// All evaluations of one row (one member per training seed / evaluation).
#[derive(Debug, Clone)]
pub struct Row {
    pub kind: RowKind,
    pub members: Vec<Member>,
}

impl Row {
    /// A number of every member's overall summary; `None` if any member lacks it.
    pub fn stat(&self, f: impl Fn(&Member) -> Option<f64>) -> Option<Stat> {
        let values: Option<Vec<f64>> = self.members.iter().map(f).collect();
        values.filter(|v| !v.is_empty()).map(|values| Stat { values })
    }

    pub fn ade(&self) -> Stat {
        self.stat(|m| Some(m.eval.overall.ade)).expect("a row has members")
    }
}

/// Everything the report is made of.
#[derive(Debug, Clone)]
pub struct Results {
    pub rows: Vec<Row>,
    /// The main (K, B): Table 1's latent rows; other latent (K, B) are sweep points.
    pub main_kb: (usize, usize),
    /// Optimiser steps of the matched-budget rows (Stage 0 + Stage 1); a baseline row trained
    /// longer is the tokens-matched one. `None`: the longest run of a kind is the matched row.
    pub matched_steps: Option<u64>,
}

impl Results {
    /// Group members into rows (sorted by kind, members by training seed).
    pub fn new(members: Vec<Member>, main_kb: (usize, usize)) -> Self {
        let mut by: BTreeMap<RowKind, Vec<Member>> = BTreeMap::new();
        for m in members {
            by.entry(RowKind::of(&m)).or_default().push(m);
        }
        let rows = by
            .into_iter()
            .map(|(kind, mut members)| {
                members.sort_by_key(|m| (m.run_seed(), m.eval.seed));
                Row { kind, members }
            })
            .collect();
        Results { rows, main_kb, matched_steps: None }
    }

    pub fn row(&self, kind: &RowKind) -> Option<&Row> {
        self.rows.iter().find(|r| &r.kind == kind)
    }

    /// Table 1's row `r`. Where a row's evaluations come at several training budgets, the
    /// paper's row is the one with the fewest steps and the matched row the one with the most
    /// (absent when there is only one budget).
    pub fn table1(&self, r: Table1Row) -> Option<&Row> {
        let key = r.key(self.main_kb);
        let mut rows: Vec<(&Row, u64)> = self
            .rows
            .iter()
            .filter_map(|row| match row.kind {
                RowKind::Model { variant, rl, gt_lwm, k, b, steps, ablation: None }
                    if (variant, rl, gt_lwm, k, b) == key =>
                {
                    Some((row, steps))
                }
                _ => None,
            })
            .collect();
        rows.sort_by_key(|x| x.1);
        if rows.is_empty() {
            return None;
        }
        // The matched row trained Stage 0 + Stage 1's steps; a longer one beside it is the
        // tokens-matched row. Without a row at those steps the longest is the matched one.
        let at_matched = self.matched_steps.and_then(|m| rows.iter().position(|x| x.1 == m));
        let i = match r {
            Table1Row::NoneTokensMatched => {
                at_matched.filter(|&i| i + 1 < rows.len()).map(|_| rows.len() - 1)?
            }
            _ if r.matched() => at_matched.unwrap_or(rows.len() - 1),
            _ => 0,
        };
        // Every row but the unmatched one is a second, longer run of its kind.
        let longer = r.matched() || r == Table1Row::NoneTokensMatched;
        (!longer || i > 0).then(|| rows[i].0)
    }

    /// The App.-C sweep: latent rows with GT LWM and no RL, by reasoning tokens.
    pub fn sweep(&self) -> Vec<&Row> {
        let mut v: Vec<&Row> = self
            .rows
            .iter()
            .filter(|r| {
                matches!(
                    r.kind,
                    RowKind::Model {
                        variant: VariantKey::Latent,
                        rl: false,
                        gt_lwm: true,
                        ablation: None,
                        ..
                    }
                )
            })
            .collect();
        v.sort_by_key(|r| (reasoning_tokens(r), r.kind.clone()));
        v
    }

    /// Rows that are neither in Table 1, nor reference or privileged planners, nor sweep points.
    pub fn others(&self) -> Vec<&Row> {
        let t1: Vec<RowKind> =
            Table1Row::ALL.iter().filter_map(|r| self.table1(*r)).map(|r| r.kind.clone()).collect();
        let sweep: Vec<RowKind> = self.sweep().iter().map(|r| r.kind.clone()).collect();
        self.rows
            .iter()
            .filter(|r| {
                !t1.contains(&r.kind)
                    && !sweep.contains(&r.kind)
                    && !matches!(
                        r.kind,
                        RowKind::Reference(_)
                            | RowKind::Privileged { .. }
                            | RowKind::Model { ablation: Some(_), .. }
                    )
            })
            .collect()
    }
}

/// Reasoning tokens per completion of a row: the evaluator's count when it wrote one, else the
/// layout's ([`crate::model::sequence::reasoning_tokens`]) for latent and LWM0-only rows, 0 for
/// the others.
pub fn reasoning_tokens(r: &Row) -> usize {
    let m = &r.members[0];
    if let Some(t) = m.cost.as_ref().and_then(|c| c.reasoning_tokens) {
        return t;
    }
    let (variant, k, b) = match r.kind {
        RowKind::Model { variant: VariantKey::Latent, k, b, .. } => (Variant::Latent, k, b),
        RowKind::Model { variant: VariantKey::Lwm0, k, b, .. } => (Variant::Lwm0, k, b),
        _ => return 0,
    };
    m.model.as_ref().map_or(0, |mi| crate::model::sequence::reasoning_tokens(variant, k, b, mi.m, 0))
}

/// What `lcdrive report` is given.
pub struct ReportArgs<'a> {
    /// eval.json files or directories holding them.
    pub inputs: &'a [PathBuf],
    /// The Markdown file to write; figures go to `figures` (relative links from the Markdown).
    pub out: &'a Path,
    pub figures: &'a Path,
    /// The config the rows are described against (its (vla.k, vla.b) is the main (K, B)).
    pub config: &'a crate::config::Config,
    /// Where the config came from (printed).
    pub config_name: &'a str,
    /// `timings.json` of `lcdrive reproduce`, for the wall-time section.
    pub timings: Option<&'a Path>,
}

/// The interactive clip counts of `members`, one per benchmark (seeds that replicate the
/// benchmark score different clips), in the order of the benchmarks' paths: `139` or `139 / 147`.
pub fn interactive_counts<'m>(members: impl IntoIterator<Item = &'m Member>) -> String {
    let mut seen: Vec<(&Path, usize)> = Vec::new();
    for m in members {
        if let Some(i) = m.eval.interactive.as_ref() {
            if !seen.iter().any(|(d, _)| *d == m.data.as_path()) {
                seen.push((m.data.as_path(), i.summary.clips));
            }
        }
    }
    if seen.is_empty() {
        return "–".into();
    }
    seen.sort_by_key(|(d, _)| *d);
    seen.iter().map(|(_, n)| n.to_string()).collect::<Vec<_>>().join(" / ")
}

/// `lcdrive report`: read, merge, write RESULTS.md and the figures. Returns a summary.
pub fn run(a: &ReportArgs) -> Result<String> {
    let files = find_eval_files(a.inputs)?;
    if files.is_empty() {
        bail!("no eval.json files under {:?}", a.inputs);
    }
    let inputs = files.iter().map(|f| EvalInput::read(f)).collect::<Result<Vec<_>>>()?;
    let members = input::merge_shards(inputs)?;
    let n_members = members.len();
    let mut res = Results::new(members, (a.config.vla.k, a.config.vla.b));
    res.matched_steps = Some((a.config.train.stage0.steps + a.config.train.stage1.steps) as u64);
    std::fs::create_dir_all(a.figures).with_context(|| format!("creating {}", a.figures.display()))?;
    let mut figures = Vec::new();
    let mut figures_written: Vec<PathBuf> = Vec::new();
    if let Some(png) = plot::efficiency_curve(&res)? {
        let p = a.figures.join("efficiency.png");
        png.write_png(&p)?;
        figures.push(("efficiency", p));
    }
    let timings = a.timings.filter(|p| p.exists()).map(crate::report::input::Timings::read).transpose()?;
    let curves = curves::write(&res, a.figures)?;
    let driven = closed_loop::read(&crate::eval::find_closed_loop_files(a.inputs)?, &res)?;
    if let Some((p, _)) = &curves {
        figures_written.push(p.clone());
    }
    let md = markdown::results_md(&res, a, &figures, curves.as_ref(), timings.as_ref(), &driven)?;
    crate::fsutil::atomic_write(a.out, md.as_bytes())?;
    let claims = claims::check(&res);
    let mut s = format!(
        "merged {} eval.json files into {} evaluations, {} rows → {}\n",
        files.len(),
        n_members,
        res.rows.len(),
        a.out.display()
    );
    for p in figures.iter().map(|f| &f.1).chain(&figures_written) {
        s.push_str(&format!("wrote {}\n", p.display()));
    }
    for c in &claims {
        s.push_str(&format!("claim: {} — {}\n", c.claim, c.verdict.word()));
    }
    for h in headroom::check(&res) {
        s.push_str(&format!("headroom: {}\n", h.summary()));
    }
    for c in headroom::lwm0_check(&res) {
        s.push_str(&format!(
            "lwm0* vs none, seed {} ({} steps), interactive: {} m, {:.1} % better, z {:.1} — {}\n",
            c.seed,
            c.steps,
            c.diff.fmt_signed(3),
            100.0 * c.relative,
            c.z,
            if c.met { "met" } else { "not met" }
        ));
    }
    for u in usage::check(&res) {
        for l in u.summary() {
            s.push_str(&format!("usage: {l}\n"));
        }
    }
    for d in &driven {
        s.push_str(&format!(
            "closed loop: {} PDMS (v1) {}, EPDMS (v2) {}\n",
            d.label,
            d.pdms.fmt(3),
            d.epdms.fmt(3)
        ));
    }
    Ok(s)
}
