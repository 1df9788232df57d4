//! RESULTS.md: every section of the report, from the merged rows.
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Result;

use super::claims;
use super::input::Member;
use super::{interactive_counts, reasoning_tokens, ReportArgs, Results, Row, RowKind, Stat, Table1Row};
use crate::data::clip::Scenario;
use crate::eval::reasoning::Reasoning;
use crate::eval::Summary;
use crate::report::input::Timings;

fn cell(s: Option<Stat>, bold: bool) -> String {
    match s {
        Some(s) if bold => format!("**{}**", s.fmt(3)),
        Some(s) => s.fmt(3),
        None => "n/a".into(),
    }
}

type Metric = (&'static str, fn(&Summary) -> Option<f64>);

const METRICS: [Metric; 9] = [
    ("ADE ↓", |s| Some(s.ade)),
    ("OffRoad₂.₅ ↓", |s| s.offroad_2_5),
    ("OffRoad₅.₀ ↓", |s| s.offroad_5_0),
    ("Coll₂.₅ ↓", |s| Some(s.coll_2_5)),
    ("Coll₅.₀ ↓", |s| Some(s.coll_5_0)),
    ("Corner Dist. ↓", |s| Some(s.corner_dist)),
    ("minADE ↓", |s| Some(s.min_ade)),
    ("ADE of the samples' mean ↓", |s| s.mean_plan_ade),
    ("FDE ↓", |s| Some(s.fde)),
];

/// Table 1's Interactive columns: metrics over the clips whose agent dependence exceeds the
/// threshold (absent in evaluations without the subset, or where it is empty).
const INTERACTIVE: [Metric; 2] =
    [("Interactive ADE ↓", |s| Some(s.ade)), ("Interactive Coll₅.₀ ↓", |s| Some(s.coll_5_0))];

/// The interactive subset of one evaluation, when it has clips.
fn interactive(m: &Member) -> Option<&Summary> {
    m.eval.interactive.as_ref().and_then(|i| i.nonempty())
}

/// The interactive clip count of a row (per benchmark when its seeds have their own).
/// The paper's Table-1 ADE of a row, `–` for rows the paper does not have.
fn paper(r: Table1Row) -> String {
    r.paper_ade().map_or("–".into(), |a| format!("{a:.3}"))
}

fn interactive_clips(r: &Row) -> String {
    interactive_counts(&r.members)
}

fn seeds(r: &Row) -> String {
    let s: Vec<String> = r.members.iter().map(|m| m.run_seed().to_string()).collect();
    s.join(", ")
}

fn check(b: bool) -> &'static str {
    if b {
        "✓"
    } else {
        ""
    }
}

/// Table 1 in the paper's layout; the best mean of each column among the model rows in bold.
pub fn table1(res: &Results) -> String {
    let mut s = String::from("| Reason | GT LWM | RL |");
    for (name, _) in METRICS.iter().chain(&INTERACTIVE) {
        let _ = write!(s, " {name} |");
    }
    s.push_str(
        " ADE 95 % interval | Interactive clips | seeds | training steps | paper ADE |\n|---|:-:|:-:|",
    );
    s.push_str(&"---|".repeat(METRICS.len() + INTERACTIVE.len() + 5));
    s.push('\n');
    // Each column's value of a row: over all clips, then over the interactive ones.
    let columns: Vec<Box<dyn Fn(&Member) -> Option<f64>>> = METRICS
        .iter()
        .map(|&(_, f)| Box::new(move |m: &Member| f(&m.eval.overall)) as Box<dyn Fn(&Member) -> Option<f64>>)
        .chain(INTERACTIVE.iter().map(|&(_, f)| {
            Box::new(move |m: &Member| interactive(m).and_then(f)) as Box<dyn Fn(&Member) -> Option<f64>>
        }))
        .collect();
    let best: Vec<f64> = columns
        .iter()
        .map(|f| {
            Table1Row::ALL
                .iter()
                .filter_map(|r| res.table1(*r))
                .filter_map(|row| row.stat(f).map(|s| s.mean()))
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    for r in Table1Row::ALL {
        let found = res.table1(r);
        // The tokens-matched control is opt-in (`reproduce.tokens_matched_baseline`): a run that
        // did not ask for it has nothing to say about it.
        if found.is_none() && r == Table1Row::NoneTokensMatched {
            continue;
        }
        let (label, gt, rl) = r.label();
        let _ = write!(s, "| {label} | {} | {} |", check(gt), check(rl));
        match found {
            Some(row) => {
                for (f, b) in columns.iter().zip(&best) {
                    let st = row.stat(f);
                    let is_best = st.as_ref().is_some_and(|x| x.mean() <= *b);
                    let _ = write!(s, " {} |", cell(st, is_best));
                }
                let ci = super::bootstrap::ade(row).map(|i| format!("[{:.3}, {:.3}]", i.lo, i.hi));
                let steps = match row.kind {
                    RowKind::Model { steps, .. } | RowKind::Privileged { steps, .. } => steps.to_string(),
                    RowKind::Reference(_) => String::new(),
                };
                let _ = writeln!(
                    s,
                    " {} | {} | {} | {steps} | {} |",
                    ci.unwrap_or_default(),
                    interactive_clips(row),
                    seeds(row),
                    paper(r)
                );
            }
            None => {
                s.push_str(&" – |".repeat(columns.len() + 2));
                let _ = writeln!(s, " not run | | {} |", paper(r));
            }
        }
    }
    s
}

/// The reference planners: expert, tokenizer floor, constant velocity, and the privileged ones.
pub fn references(res: &Results) -> String {
    let refs: Vec<&Row> = res
        .rows
        .iter()
        .filter(|r| matches!(r.kind, RowKind::Reference(_) | RowKind::Privileged { .. }))
        .collect();
    if refs.is_empty() {
        return "No reference planner was evaluated.\n".into();
    }
    let mut s = String::from("| Planner |");
    for (name, _) in METRICS.iter().chain(&INTERACTIVE) {
        let _ = write!(s, " {name} |");
    }
    s.push_str(" Interactive clips |\n|---|");
    s.push_str(&"---|".repeat(METRICS.len() + INTERACTIVE.len() + 1));
    s.push('\n');
    for r in refs {
        let _ = write!(s, "| {} |", r.kind.label());
        for (_, f) in METRICS {
            let _ = write!(s, " {} |", cell(r.stat(|m| f(&m.eval.overall)), false));
        }
        for (_, f) in INTERACTIVE {
            let _ = write!(s, " {} |", cell(r.stat(|m| interactive(m).and_then(f)), false));
        }
        let _ = writeln!(s, " {} |", interactive_clips(r));
    }
    s
}

/// The paper's Table 2 columns.
const TABLE2: [Table1Row; 6] = [
    Table1Row::Lwm0Star,
    Table1Row::LatentStar,
    Table1Row::LatentStarRl,
    Table1Row::None,
    Table1Row::TextCot,
    Table1Row::LcDrive,
];

/// Table 2: ADE per scenario category (mean ± s.d. over seeds), the paper's columns.
pub fn table2(res: &Results) -> String {
    let mut s = String::from("| Scenario Category (clips) |");
    for r in TABLE2 {
        let _ = write!(s, " {} |", r.short());
    }
    s.push_str("\n|---|");
    s.push_str(&"---|".repeat(TABLE2.len()));
    s.push('\n');
    let per = |row: &Row, sc: &str| {
        row.stat(|m| m.eval.per_scenario.iter().find(|p| p.scenario == sc).map(|p| p.summary.ade))
    };
    let clips = |sc: &str| {
        res.rows
            .iter()
            .flat_map(|r| &r.members)
            .filter_map(|m| m.eval.per_scenario.iter().find(|p| p.scenario == sc).map(|p| p.summary.clips))
            .max()
    };
    for sc in Scenario::ALL.iter().map(|s| s.name()) {
        let Some(n) = clips(sc) else { continue };
        let cells: Vec<Option<Stat>> =
            TABLE2.iter().map(|r| res.table1(*r).and_then(|row| per(row, sc))).collect();
        let best = cells.iter().flatten().map(Stat::mean).fold(f64::INFINITY, f64::min);
        let _ = write!(s, "| {sc} ({n}) |");
        for c in cells {
            let b = c.as_ref().is_some_and(|x| x.mean() <= best);
            let _ = write!(s, " {} |", if c.is_some() { cell(c, b) } else { "–".into() });
        }
        s.push('\n');
    }
    s.push_str("| **Overall** |");
    for r in TABLE2 {
        let _ = write!(s, " {} |", res.table1(r).map(|row| row.ade().fmt(3)).unwrap_or_else(|| "–".into()));
    }
    s.push('\n');
    let n = interactive_counts(res.rows.iter().flat_map(|r| &r.members));
    let _ = write!(s, "| **Interactive** ({n}) |");
    for r in TABLE2 {
        let st = res.table1(r).and_then(|row| row.stat(|m| interactive(m).map(|i| i.ade)));
        let _ = write!(s, " {} |", st.map(|x| x.fmt(3)).unwrap_or_else(|| "–".into()));
    }
    s.push('\n');
    s
}

fn reasoning_stat(row: &Row, f: fn(&Reasoning) -> Option<f64>) -> Option<Stat> {
    row.stat(|m| m.eval.reasoning.as_ref().and_then(|r| f(&r.mean)))
}

/// App. B: the four reasoning metrics for every latent Table-1 row that has them.
pub fn reasoning(res: &Results) -> String {
    let cols: Vec<(Table1Row, &Row)> =
        [Table1Row::LatentStar, Table1Row::LatentStarRl, Table1Row::Latent, Table1Row::LcDrive]
            .into_iter()
            .filter_map(|r| res.table1(r).map(|row| (r, row)))
            .filter(|(_, row)| row.members.iter().all(|m| m.eval.reasoning.is_some()))
            .collect();
    if cols.is_empty() {
        return "Not available: no latent row's eval.json carries the reasoning analysis.\n".into();
    }
    let mut s = String::from("| Metric (ADE, m) |");
    for (r, row) in &cols {
        let r0 = row.members[0].eval.reasoning.expect("filtered");
        let _ = write!(s, " {} ({} clips, H = {}) |", r.short(), r0.clips, r0.mean.steps);
    }
    s.push_str(" paper No RL / With RL (GT LWM) |\n|---|");
    s.push_str(&"---|".repeat(cols.len() + 1));
    s.push('\n');
    let metrics: [(&str, fn(&Reasoning) -> Option<f64>, &str); 4] = [
        ("Reasoning Diversity", |r| r.diversity, "0.412 / 0.353"),
        ("Reasoning–Action Alignment", |r| Some(r.alignment), "0.614 / 0.581"),
        ("Reasoning Quality", |r| Some(r.quality), "0.976 / 0.961"),
        ("Final-Action Quality", |r| Some(r.final_action), "0.784 / 0.749"),
    ];
    for (name, f, paper) in metrics {
        let _ = write!(s, "| {name} |");
        for (_, row) in &cols {
            let _ = write!(s, " {} |", cell(reasoning_stat(row, f), false));
        }
        let _ = writeln!(s, " {paper} |");
    }
    s
}

/// App. C: reasoning tokens, decoder calls and batch-1 latency per model row.
pub fn cost(res: &Results) -> String {
    let mut rows: Vec<(String, &Row)> = Table1Row::ALL
        .iter()
        .filter_map(|r| res.table1(*r).map(|row| (r.short().to_string(), row)))
        .collect();
    for row in res.sweep() {
        if !rows.iter().any(|(_, r)| r.kind == row.kind) {
            rows.push((row.kind.label(), row));
        }
    }
    if rows.is_empty() {
        return "No model row was evaluated.\n".into();
    }
    let mut s = String::from(
        "| Row | reasoning tokens / completion | sampled tokens / completion | decoder calls / clip | \
         latency median (s) | latency p90 (s) | timed clips |\n|---|---|---|---|---|---|---|\n",
    );
    for (name, row) in rows {
        let c = row.members[0].cost.as_ref();
        // The evaluator's formula ends in the count itself, e.g. `(10 + 2)·5·2 + (1 + 2 + 2) = 125`.
        let tokens =
            c.and_then(|c| c.reasoning_formula.clone()).unwrap_or_else(|| reasoning_tokens(row).to_string());
        let opt = |v: Option<usize>| v.map(|x| x.to_string()).unwrap_or_else(|| "n/a".into());
        let lat = |f: fn(&super::input::LatencyInfo) -> f64| {
            row.stat(|m| m.cost.as_ref().and_then(|c| c.latency.as_ref()).map(f))
        };
        let timed: usize = row
            .members
            .iter()
            .filter_map(|m| m.cost.as_ref().and_then(|c| c.latency.as_ref()).map(|l| l.clips))
            .sum();
        let _ = writeln!(
            s,
            "| {name} | {tokens} | {} | {} | {} | {} | {timed} |",
            opt(c.and_then(|c| c.sampled_tokens)),
            opt(c.and_then(|c| c.decoder_calls)),
            lat(|l| l.median_s).map(|x| x.fmt(4)).unwrap_or_else(|| "n/a".into()),
            lat(|l| l.p90_s).map(|x| x.fmt(4)).unwrap_or_else(|| "n/a".into()),
        );
    }
    for (r, name) in
        [(Table1Row::TextCot, "Text CoT"), (Table1Row::TextCotObservable, "Text CoT (observable)")]
    {
        let Some(t) = res.table1(r).and_then(|row| row.members[0].text.as_ref()) else { continue };
        let k = &t.tokens;
        let _ = writeln!(
            s,
            "\n{name} generated text tokens per completion: mean {:.1}, 75th percentile {:.1}, max {} over \
             {} completions ({:.0} % ended with [/TXT]); the paper's AR1 text CoT: 71.8 / 80 / 252.",
            k.mean,
            k.p75,
            k.max,
            k.count,
            100.0 * t.ended
        );
        if let Some(g) = &t.gt_tokens {
            let _ = writeln!(
                s,
                "The rationales it was taught: mean {:.1}, p75 {:.1}, max {} tokens.",
                g.mean, g.p75, g.max
            );
        }
        let pct = |v: Option<f64>| v.map(|x| format!("{:.1} %", 100.0 * x)).unwrap_or_else(|| "n/a".into());
        let c = &t.consistency;
        let _ = writeln!(
            s,
            "{name} text–trajectory consistency (rule-based, `text::consistency`): {} of the {} samples that \
             make a claim (speed {}, lateral {}); the same rules on the rationales it was taught vs the expert: {}.",
            pct(c.consistency),
            c.with_claims,
            pct(c.speed_consistency),
            pct(c.lateral_consistency),
            pct(t.gt_consistency.consistency)
        );
    }
    s
}

/// App. C: the (K, B) sweep as a table.
pub fn sweep(res: &Results) -> String {
    let pts = res.sweep();
    if pts.is_empty() {
        return "No latent row with GT LWM and without RL was evaluated.\n".into();
    }
    let mut s =
        String::from("| K | B | reasoning tokens | ADE (GT LWM, no RL) | seeds |\n|---|---|---|---|---|\n");
    if let Some(b) = res.table1(Table1Row::Lwm0Star) {
        let _ = writeln!(
            s,
            "| 0 | – (LWM0-only*) | {} | {} | {} |",
            reasoning_tokens(b),
            b.ade().fmt(3),
            seeds(b)
        );
    }
    for r in pts {
        if let RowKind::Model { k, b, .. } = r.kind {
            let _ =
                writeln!(s, "| {k} | {b} | {} | {} | {} |", reasoning_tokens(r), r.ade().fmt(3), seeds(r));
        }
    }
    s
}

/// A flattened `a.b.c → value` view of a JSON config, for key-by-key differences.
fn flatten(v: &serde_json::Value, prefix: &str, out: &mut BTreeMap<String, String>) {
    match v {
        serde_json::Value::Object(o) => {
            for (k, x) in o {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                flatten(x, &key, out);
            }
        }
        other => {
            out.insert(prefix.to_string(), other.to_string());
        }
    }
}

/// The training config of a model row (its run.json), of a privileged row (its privileged.json),
/// or else the evaluation's.
fn row_config(m: &Member) -> serde_json::Value {
    let from_run = match (&m.model, &m.privileged) {
        (Some(mi), _) => crate::run::RunInfo::read(&mi.run).and_then(|i| i.config()).ok(),
        (None, Some(p)) => {
            crate::run::privileged::PrivilegedRunInfo::read(&p.run).and_then(|i| i.config()).ok()
        }
        (None, None) => None,
    };
    from_run.and_then(|c| serde_json::to_value(c).ok()).unwrap_or_else(|| m.config.clone())
}

/// The keys whose values differ from `base`; path-valued keys (`text.tokenizer`, `*_dir`) are
/// shown through `rel` (relative to the report), whatever directory the run was started from.
fn config_diff(
    base: &BTreeMap<String, String>,
    v: &serde_json::Value,
    rel: &dyn Fn(&Path) -> String,
) -> String {
    let mut cur = BTreeMap::new();
    flatten(v, "", &mut cur);
    let is_path = |k: &str| {
        let last = k.rsplit('.').next().unwrap_or(k);
        last == "tokenizer" || last.ends_with("_dir")
    };
    let d: Vec<String> = cur
        .iter()
        .filter(|(k, x)| base.get(*k) != Some(*x))
        .map(|(k, x)| {
            let x = x.trim_matches('"');
            let x = if is_path(k) && x != "null" { rel(Path::new(x)) } else { x.to_string() };
            format!("`{k}={x}`")
        })
        .collect();
    if d.is_empty() {
        "—".into()
    } else {
        d.join(" ")
    }
}

/// Every evaluation behind the tables: where it came from, its seeds, and how its config
/// differs from the report's.
/// `p` relative to `root` when it lies below it, however either was written (relative to the
/// working directory, absolute, through `.` or symbolic links); otherwise `p` as given.
pub fn relative_to(p: &Path, root: &Path) -> String {
    let full =
        |x: &Path| std::fs::canonicalize(x).or_else(|_| std::path::absolute(x)).unwrap_or(x.to_path_buf());
    match full(p).strip_prefix(full(root)) {
        Ok(r) if !r.as_os_str().is_empty() => r.display().to_string(),
        _ => p.display().to_string(),
    }
}

pub fn provenance(res: &Results, base_cfg: &crate::config::Config, root: &Path) -> Result<String> {
    let mut base = BTreeMap::new();
    flatten(&serde_json::to_value(base_cfg)?, "", &mut base);
    let rel = |p: &Path| relative_to(p, root);
    let mut s = String::from(
        "| Row | eval.json | run (stage, step) | training seed | eval seed | clips × samples | T / top-p | \
         config differences |\n|---|---|---|---|---|---|---|---|\n",
    );
    let mut rows: Vec<(String, &Row)> = Table1Row::ALL
        .iter()
        .filter_map(|r| res.table1(*r).map(|row| (r.short().to_string(), row)))
        .collect();
    for r in &res.rows {
        if !rows.iter().any(|(_, x)| x.kind == r.kind) {
            rows.push((r.kind.label(), r));
        }
    }
    for (name, row) in rows {
        for m in &row.members {
            let files: Vec<String> = m.files.iter().map(|f| rel(f)).collect();
            let files = if files.len() > 1 {
                format!("{} (+{} shards)", files[0], files.len() - 1)
            } else {
                files[0].clone()
            };
            let (run, sampling) = match (&m.model, &m.privileged) {
                (None, Some(p)) => {
                    (format!("{} (privileged, {})", rel(&p.run), p.step), "deterministic".into())
                }
                (Some(mi), _) => (
                    format!("{} ({}, {})", rel(&mi.run), mi.stage, mi.step),
                    match (mi.temperature, mi.top_p) {
                        (Some(t), Some(p)) => format!("{t} / {p}"),
                        _ => "n/a".into(),
                    },
                ),
                (None, None) => ("—".into(), "—".into()),
            };
            let trained = m.model.is_some() || m.privileged.is_some();
            let seed = if trained { m.run_seed().to_string() } else { "—".into() };
            let _ = writeln!(
                s,
                "| {name} | {files} | {run} | {seed} | {} | {} × {} | {sampling} | {} |",
                m.eval.seed,
                m.eval.overall.clips,
                m.eval.samples,
                config_diff(&base, &row_config(m), &rel),
            );
        }
    }
    Ok(s)
}

fn timings_section(t: &Timings) -> String {
    let mut s = String::from("| Step | wall (s) | status |\n|---|---|---|\n");
    let mut by_group: BTreeMap<String, f64> = BTreeMap::new();
    for st in &t.steps {
        let _ = writeln!(s, "| {} | {:.1} | {} |", st.name, st.seconds, st.status);
        *by_group.entry(st.group.clone()).or_default() += st.seconds;
    }
    let total: f64 = t.steps.iter().map(|x| x.seconds).sum();
    let _ = writeln!(s, "| **sum of the steps** | **{total:.1}** ({:.1} min) | |", total / 60.0);
    if t.wall_seconds > 0.0 {
        let _ = writeln!(
            s,
            "| **job wall time** | **{:.1}** ({:.1} min) | steps side by side |",
            t.wall_seconds,
            t.wall_seconds / 60.0
        );
    }
    s.push_str("\nBy stage: ");
    let parts: Vec<String> = by_group.iter().map(|(g, x)| format!("{g} {x:.0} s")).collect();
    s.push_str(&parts.join(", "));
    s.push('\n');
    s
}

/// Per Table-1 row: its optimiser steps and the wall time of the training runs along its chain
/// (Stage 0 → 1 → 2, the runs' steps in `timings.json`, whose names are the run directories
/// relative to it), mean and range over the seeds.
fn budgets(res: &Results, t: &Timings, timings_dir: &Path) -> String {
    let dir = timings_dir.canonicalize().unwrap_or_else(|_| timings_dir.to_path_buf());
    let seconds = |run: &Path| -> Option<f64> {
        let (mut total, mut cur) = (0.0, Some(run.to_path_buf()));
        while let Some(r) = cur {
            let r = r.canonicalize().unwrap_or(r);
            let name = r.strip_prefix(&dir).ok()?.to_string_lossy().to_string();
            total += t.steps.iter().find(|st| st.name == name)?.seconds;
            cur = crate::run::RunInfo::read(&r).ok()?.init;
        }
        Some(total)
    };
    // Training tokens: each run's last logged `tokens` (decoder positions × sequences seen).
    let tokens = |run: &Path| -> Option<f64> {
        let (mut total, mut cur) = (0.0, Some(run.to_path_buf()));
        while let Some(r) = cur {
            let text = std::fs::read_to_string(r.join("metrics.jsonl")).ok()?;
            let last = text
                .lines()
                .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                .filter_map(|v| v.get("tokens").and_then(|t| t.as_f64()))
                .last()?;
            total += last;
            cur = crate::run::RunInfo::read(&r).ok()?.init;
        }
        Some(total)
    };
    let mut s = String::from(
        "| Row | training steps | training tokens (M, mean over seeds) | training wall time (min, mean [min, max] over \
         seeds) | seeds |\n|---|---|---|---|---|\n",
    );
    let mut any = false;
    let mut mean_tokens = std::collections::BTreeMap::new();
    for r in Table1Row::ALL {
        let Some(row) = res.table1(r) else { continue };
        let secs: Option<Vec<f64>> =
            row.members.iter().map(|m| m.model.as_ref().and_then(|x| seconds(&x.run))).collect();
        let Some(secs) = secs.filter(|v| !v.is_empty()) else { continue };
        any = true;
        let mean = secs.iter().sum::<f64>() / secs.len() as f64 / 60.0;
        let (lo, hi) = secs.iter().fold((f64::INFINITY, 0.0f64), |(a, b), &x| (a.min(x), b.max(x)));
        let steps = match row.kind {
            RowKind::Model { steps, .. } => steps.to_string(),
            _ => "–".into(),
        };
        let toks: Option<Vec<f64>> =
            row.members.iter().map(|m| m.model.as_ref().and_then(|x| tokens(&x.run))).collect();
        let toks = toks.filter(|v| !v.is_empty()).map(|v| v.iter().sum::<f64>() / v.len() as f64);
        if let Some(t) = toks {
            mean_tokens.insert(r, t);
        }
        let toks = toks.map_or("–".into(), |t| format!("{:.2}", t / 1e6));
        let _ = writeln!(
            s,
            "| {} | {steps} | {toks} | {mean:.1} [{:.1}, {:.1}] | {} |",
            r.short(),
            lo / 60.0,
            hi / 60.0,
            seeds(row)
        );
    }
    if !any {
        return String::new();
    }
    // Matched steps are not matched tokens: a latent sequence is longer than a baseline's.
    let ratios: Vec<String> = [Table1Row::NoneMatched, Table1Row::Lwm0StarMatched, Table1Row::TextCotMatched]
        .iter()
        .filter_map(|base| {
            let (l, b) = (mean_tokens.get(&Table1Row::Latent)?, mean_tokens.get(base)?);
            Some(format!("{} {:.2}×", base.short(), l / b))
        })
        .collect();
    if !ratios.is_empty() {
        let _ = writeln!(
            s,
            "\nAt equal steps Latent CoT trains on more tokens than each matched baseline: {} (its sequences carry \
             the proposal and LWM tokens). The \
             claims compare at matched steps; a baseline at matched tokens trains that many times longer \
             (`reproduce.tokens_matched_baseline`).",
            ratios.join(", ")
        );
    }
    s
}

/// Latent CoT against None trained on as many decoder tokens, on the seeds that row has (the
/// first only in `reproduce`), with None at matched steps on the same seeds beside it.
fn tokens_matched(res: &Results) -> String {
    let (Some(tok), Some(latent)) = (res.table1(Table1Row::NoneTokensMatched), res.table1(Table1Row::Latent))
    else {
        return String::new();
    };
    let seeds: Vec<u64> = tok.members.iter().map(|m| m.run_seed()).collect();
    let on_seeds = |row: &Row| Row {
        kind: row.kind.clone(),
        members: row.members.iter().filter(|m| seeds.contains(&m.run_seed())).cloned().collect(),
    };
    let latent = on_seeds(latent);
    let Some(d) = super::bootstrap::ade_difference(&latent, tok) else { return String::new() };
    let steps = match tok.kind {
        RowKind::Model { steps, .. } => steps,
        _ => 0,
    };
    let fmt = |r: &Row| super::bootstrap::ade(r).map_or("–".into(), |i| i.fmt(3));
    let mut s = format!(
        "\nMatched tokens: None trained for {steps} steps has seen as many decoder tokens as Latent CoT over its \
         Stage 0 and Stage 1. On seed{} {}: None (matched tokens) {} m, Latent CoT {} m, difference (Latent CoT − None) {} m \
         (paired bootstrap over clips)",
        if seeds.len() == 1 { "" } else { "s" },
        seeds.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(", "),
        fmt(tok),
        fmt(&latent),
        d.fmt_signed(3)
    );
    if let Some(m) = res.table1(Table1Row::NoneMatched).map(on_seeds) {
        if let Some(dm) = super::bootstrap::ade_difference(&m, tok) {
            let _ = write!(
                s,
                "; None at matched steps {} m, {} m against the longer run",
                fmt(&m),
                dm.fmt_signed(3)
            );
        }
    }
    s.push_str(".\n");
    s
}

/// What the Text CoT row was taught that the latent rows are not given.
const TEXT_COT_NOTE: &str = "What Text CoT is taught that no latent row is given: its training rationales are the \
    synthesiser's templates (`world::scenarios`), which name the scenario's coming event (a lead vehicle that will \
    brake to a stop, a car that will cut in, a pedestrian that will cross), the manoeuvre the expert will make (turn \
    left or right at the intersection, change to the left or right lane: the route, which the cameras and the ego \
    history do not reveal), and the driver's hidden desired speed, the speed limit times its style factor (\"keep lane at \
    about 15 m/s\"). At test time it \
    writes its own rationale from the inputs, but it was trained to predict these: read its row as a model \
    supervised on the expert's intent.";

/// What the observable-rationale Text CoT row was taught instead.
const TEXT_OBSERVABLE_NOTE: &str = "Text CoT, observable rationales: the same recipe at the matched budget, its \
    rationales written from what each clip shows at t0 (`text::observable`: the ego's speed, the road users in view \
    with their gap, side and closing speed, and a decision derived from those by fixed rules — e.g. \"ego at 12 m/s, \
    vehicle 20 m ahead in our lane, closing at 7 m/s: slow down\"). Nothing from the future, the route or the \
    driver's hidden speed: its distance to the scripted Text CoT is what the privileged content of those rationales \
    is worth here.";

/// The whole RESULTS.md.
pub fn results_md(
    res: &Results,
    a: &ReportArgs,
    figures: &[(&str, PathBuf)],
    curves: Option<&(PathBuf, String)>,
    timings: Option<&Timings>,
    closed: &[super::closed_loop::Driven],
) -> Result<String> {
    let root = a.out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let rel = |p: &Path| p.strip_prefix(root).unwrap_or(p).display().to_string();
    let mut s = String::from("# Results\n\n");
    let any = res.rows.iter().flat_map(|r| &r.members).next();
    if let Some(m) = any {
        let _ = writeln!(
            s,
            "Written by `lcdrive report` from {} evaluations (config `{}`, main (K, B) = ({}, {})). \
             Split `{}` of `{}`: {} clips × {} samples per clip. Every number is a mean over clips of \
             the per-clip mean over samples (paper §4.1); rates are in %. Rows with several training \
             seeds show mean ± s.d. over the seeds; the ADE interval is 95 % from a bootstrap over \
             seeds and clips.\n",
            res.rows.iter().map(|r| r.members.len()).sum::<usize>(),
            a.config_name,
            res.main_kb.0,
            res.main_kb.1,
            m.split,
            relative_to(&m.data, root),
            m.eval.overall.clips,
            m.eval.samples
        );
        let mut datasets: Vec<String> =
            res.rows.iter().flat_map(|r| &r.members).map(|m| relative_to(&m.data, root)).collect();
        datasets.sort();
        datasets.dedup();
        if datasets.len() > 1 {
            let _ = writeln!(
                s,
                "The seeds are whole replicates: {} benchmarks ({}), each with its own codebook and LWM \
                 encoder; a row's seeds are evaluated on their own benchmark's split, and intervals draw \
                 clips within each seed.\n",
                datasets.len(),
                datasets.iter().map(|d| format!("`{d}`")).collect::<Vec<_>>().join(", ")
            );
        }
        let _ = writeln!(
            s,
            "{}. `*`: GT LWM tokens \
             (encoded from ground-truth boxes along the model's own proposals). The paper's numbers \
             (PhysicalAI-AV, a 0.5 B model trained on 87 h) are shown for orientation only: this is the \
             embedded synthetic benchmark at laptop scale.\n",
            capitalise(&m.eval.ego_box.describe(m.eval.overall.clips))
        );
        if let Some(i) = &m.eval.interactive {
            let _ = write!(
                s,
                "Interactive: the {} of {} clips{} whose agent dependence — the expert's ADE between its \
                 recorded future and the one re-simulated with the other road users hidden — exceeds {} m",
                interactive_counts(res.rows.iter().flat_map(|r| &r.members)),
                m.eval.overall.clips,
                if datasets.len() > 1 { " (per benchmark, in the order above)" } else { "" },
                i.threshold_m
            );
            if i.unknown_clips > 0 {
                let _ = write!(s, " ({} clips of unknown dependence are excluded)", i.unknown_clips);
            }
            s.push_str(".\n\n");
        }
    }
    if let Some(t) = timings {
        let total: f64 = t.steps.iter().map(|x| x.seconds).sum();
        if t.wall_seconds > 0.0 {
            let _ = writeln!(
                s,
                "Produced by `lcdrive reproduce` in {:.1} min of wall time (independent steps side by \
                 side; the steps' own times, see \"Wall time\", sum to {:.1} min).\n",
                t.wall_seconds / 60.0,
                total / 60.0
            );
        } else {
            let _ = writeln!(
                s,
                "Produced by `lcdrive reproduce` in {:.1} min of wall time (sum of the steps below, see \
                 \"Wall time\").\n",
                total / 60.0
            );
        }
    }
    s.push_str("## Table 1 — main results\n\n");
    s.push_str(&table1(res));
    if res.table1(Table1Row::TextCot).is_some() {
        let _ = writeln!(s, "\n{TEXT_COT_NOTE}");
    }
    if let Some(obs) = res.table1(Table1Row::TextCotObservable) {
        let _ = write!(s, "\n{TEXT_OBSERVABLE_NOTE}");
        for (r, what) in [
            (Table1Row::TextCotMatched, "the scripted rationales at the same steps"),
            (Table1Row::NoneMatched, "no reasoning at the same steps"),
        ] {
            let (Some(other), Some(d)) =
                (res.table1(r), res.table1(r).and_then(|o| super::bootstrap::ade_difference(obs, o)))
            else {
                continue;
            };
            let _ = write!(
                s,
                " Against {what} ({}): ADE {} vs {}, difference {} m (paired bootstrap over seeds and clips).",
                r.short(),
                super::bootstrap::ade(obs).map_or("–".into(), |i| i.fmt(3)),
                super::bootstrap::ade(other).map_or("–".into(), |i| i.fmt(3)),
                d.fmt_signed(3)
            );
        }
        s.push('\n');
    }
    s.push_str(&tokens_matched(res));
    if let (Some(t), Some(path)) = (timings, a.timings) {
        let b = budgets(res, t, path.parent().unwrap_or(Path::new(".")));
        if !b.is_empty() {
            let _ = write!(
                s,
                "\nTraining budgets: optimiser steps along each row's chain of runs, the decoder tokens they \
                 trained on (sequence positions × sequences; Stage 2: each clip's G completions) and the wall time \
                 of those runs (one process each, side by side with another; LWM pretraining, shared, not \
                 counted):\n\n{b}"
            );
        }
    }
    s.push_str(
        "\nReference planners (no model; the privileged ones see no camera but the ground truth), and \
         predictions scored with `eval --planner file`:\n\n",
    );
    s.push_str(&references(res));
    s.push_str("\n## What the world knowledge is worth here\n\n");
    s.push_str(&super::headroom::markdown(res));
    s.push_str("\n## Closed loop\n\n");
    s.push_str(&super::closed_loop::markdown(closed, root));
    for (dir, what) in
        [("fig4", "Fig. 4 (open loop, LCDrive)"), ("closed-loop", "LCDrive's closed-loop rollouts")]
    {
        let index = a.figures.join(dir).join("index.md");
        if index.exists() {
            let _ = writeln!(s, "\n{what}, a few clips per scenario: [{}]({}).", rel(&index), rel(&index));
        }
    }
    s.push_str("\n## Table 2 — ADE by scenario\n\n");
    s.push_str(&table2(res));
    s.push_str("\n## Reasoning analysis (App. B)\n\n");
    s.push_str(
        "Per sample over the first H = min(50, 10·K) steps: Diversity = ADE between the two branches' \
         proposal rollouts, Alignment = min over branches of ADE(final, proposal), Quality = mean over \
         branches of ADE(proposal, GT), Final-Action = ADE(final, GT).\n\n",
    );
    s.push_str(&reasoning(res));
    s.push_str("\n## Does the action use the reasoning?\n\n");
    s.push_str(&super::usage::markdown(res));
    s.push_str("\n## Inference cost (App. C)\n\n");
    s.push_str(&cost(res));
    s.push_str("\n## Efficiency curve (App. C)\n\n");
    s.push_str(&sweep(res));
    for (name, p) in figures {
        let _ = writeln!(s, "\n![{name}]({})", rel(p));
    }
    if let Some((png, table)) = curves {
        let _ = write!(
            s,
            "\n## Learning curves\n\nGreedy validation ADE on the first `train.val_ade_clips` val clips, every \
             `val_every` steps of Stage 0 and of the Stage-1 run that continues it (first seed of each row; \
             Latent CoT's curve starts with LWM0-only*'s Stage-0 run, which it continues; a Text CoT run writes \
             its greedy rationale before the plan). A row has plateaued when the last {:.0} % of its steps improved this ADE by less than {:.0} %.\n\n{table}\n![learning curves]({})\n",
            100.0 * super::curves::PLATEAU_TAIL,
            100.0 * super::curves::PLATEAU_GAIN,
            rel(png)
        );
    }
    s.push_str("\n## Claims check\n\n");
    s.push_str(&claims::markdown(&claims::check(res)));
    let others = res.others();
    if !others.is_empty() {
        s.push_str("\n## Other rows\n\n| Row | ADE | Coll₅.₀ | seeds |\n|---|---|---|---|\n");
        for r in others {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} |",
                r.kind.label(),
                r.ade().fmt(3),
                cell(r.stat(|m| Some(m.eval.overall.coll_5_0)), false),
                seeds(r)
            );
        }
    }
    s.push_str("\n## Rows: config and seed\n\n");
    s.push_str(&provenance(res, a.config, root)?);
    if let Some(t) = timings {
        s.push_str("\n## Wall time\n\n");
        s.push_str(&timings_section(t));
    }
    Ok(s)
}

#[cfg(test)]
mod relative_tests {
    use super::relative_to;

    /// Paths in RESULTS.md are relative to the report's directory whether the job was given
    /// relative or absolute paths.
    #[test]
    fn paths_come_out_relative_to_the_report() {
        let d = tempfile::tempdir().unwrap();
        let run = d.path().join("seed0/s0-none");
        std::fs::create_dir_all(&run).unwrap();
        assert_eq!(relative_to(&run, d.path()), "seed0/s0-none");
        let dotted = d.path().join(".").join("seed0/s0-none");
        assert_eq!(relative_to(&dotted, d.path()), "seed0/s0-none");
        let cwd = std::env::current_dir().unwrap();
        let here = cwd.join("Cargo.toml");
        assert_eq!(relative_to(std::path::Path::new("Cargo.toml"), &cwd), "Cargo.toml");
        assert_eq!(relative_to(&here, std::path::Path::new(".")), "Cargo.toml");
        // Outside the root: as given.
        assert_eq!(relative_to(&run, &cwd), run.display().to_string());
    }

    /// A path-valued config key differing from the report's config is shown relative to the
    /// report too; other keys as they are.
    #[test]
    fn config_differences_show_paths_relative() {
        let d = tempfile::tempdir().unwrap();
        let tok = d.path().join("seed1/text-tokenizer.json");
        std::fs::create_dir_all(tok.parent().unwrap()).unwrap();
        std::fs::write(&tok, "{}").unwrap();
        let base = std::collections::BTreeMap::new();
        let v = serde_json::json!({"text": {"tokenizer": tok.display().to_string(), "max_len": 64}});
        let rel = |p: &std::path::Path| relative_to(p, d.path());
        assert_eq!(
            super::config_diff(&base, &v, &rel),
            "`text.max_len=64` `text.tokenizer=seed1/text-tokenizer.json`"
        );
    }
}

/// `s` with its first letter upper-case (a sentence from a clause).
fn capitalise(s: &str) -> String {
    let mut c = s.chars();
    c.next().map(|f| f.to_uppercase().chain(c).collect()).unwrap_or_default()
}
