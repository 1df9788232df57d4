//! The report over fabricated eval.json files whose numbers are known by construction: a planner
//! that drives the ground truth shifted sideways by `d` metres has ADE exactly `d`.
use std::path::{Path, PathBuf};

use serde_json::json;

use super::*;
use crate::config::Config;
use crate::data::clip::{Clip, Scenario};
use crate::data::fixtures::toy_clip;
use crate::eval::evaluate::{evaluate, EvalFile};
use crate::eval::{Plan, Planner};
use crate::geometry::Pose2;
use crate::rng::Rng;

struct Shifted(f64);

impl Planner for Shifted {
    fn name(&self) -> String {
        "model".into()
    }
    fn plan(&self, clip: &Clip, samples: usize, _: &mut Rng) -> anyhow::Result<Plan> {
        let t: Vec<Pose2> =
            clip.future_poses().iter().map(|p| Pose2::new(p.x, p.y + self.0, p.yaw)).collect();
        Ok(Plan { trajectories: vec![t; samples], ..Default::default() })
    }
}

fn clips() -> Vec<Clip> {
    (0..6)
        .map(|i| {
            let mut c = toy_clip(&format!("c{i}"), 5.0 + i as f32, 0.0, None);
            if i % 2 == 1 {
                c.scenario = Scenario::CutIn;
            }
            // c0 and c3 interactive, c1 and c4 not, c2 and c5 of unknown dependence.
            c.agent_dependence = [Some(2.0), Some(0.3), None][i % 3];
            c
        })
        .collect()
}

/// Write an eval.json of a model row with ADE `d` (optionally one shard of it) and return its path.
#[allow(clippy::too_many_arguments)]
fn write_row(
    dir: &Path,
    name: &str,
    variant: &str,
    rl: bool,
    lwm: Option<&str>,
    kb: (usize, usize),
    seed: u64,
    d: f64,
    shard: Option<(usize, usize)>,
) -> PathBuf {
    let all = clips();
    let picked: Vec<usize> = match shard {
        Some((i, n)) => (0..all.len()).filter(|j| j % n == i).collect(),
        None => (0..all.len()).collect(),
    };
    let sub: Vec<Clip> = picked.iter().map(|&j| all[j].clone()).collect();
    let cfg = Config::default();
    let ev = evaluate(&sub, &Shifted(d), &cfg.ego, &cfg.eval, seed, None).unwrap();
    let file = EvalFile {
        data: "data".into(),
        split: "val".into(),
        codebook: None,
        config: cfg,
        model: None,
        shard: None,
        cost: None,
        text: None,
        predictions: None,
        privileged: None,
        eval: ev,
    };
    let mut v = serde_json::to_value(&file).unwrap();
    v["model"] = json!({
        "run": format!("/runs/{}", name.split('/').next().unwrap()), "step": 10, "stage": if rl { "2" } else if variant == "latent" { "1" } else { "0" },
        "variant": variant, "rl": rl, "lwm": lwm, "k": kb.0, "b": kb.1, "m": 2, "run_seed": seed,
        "temperature": 0.6, "top_p": 0.98
    });
    if variant == "latent" {
        let tokens = 1 + 2 + kb.1 * (1 + kb.0 * 12);
        v["cost"] = json!({"reasoning_tokens": tokens, "decoder_calls": 100, "latency": {"clips": 3, "median_s": 0.01, "p90_s": 0.02}});
        // Proposals a bit worse than the final action.
        for c in v["clips"].as_array_mut().unwrap() {
            c["reasoning"] = json!({"steps": 50, "branches": kb.1, "diversity": 0.3, "alignment": 0.2, "quality": d + 0.5, "final_action": d});
        }
    }
    if let Some((i, n)) = shard {
        v["shard"] = json!({"index": i, "count": n});
        for (c, j) in v["clips"].as_array_mut().unwrap().iter_mut().zip(&picked) {
            c["index"] = json!(j);
        }
    }
    let p = dir.join(name).join("eval.json");
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
    p
}

#[test]
fn shards_merge_back_into_the_unsharded_evaluation() {
    let d = tempfile::tempdir().unwrap();
    let whole = write_row(d.path(), "whole", "none", false, None, (0, 0), 0, 0.7, None);
    let a = write_row(d.path(), "s/0", "none", false, None, (0, 0), 0, 0.7, Some((0, 2)));
    let b = write_row(d.path(), "s/1", "none", false, None, (0, 0), 0, 0.7, Some((1, 2)));
    let m = input::merge_shards(vec![EvalInput::read(&a).unwrap(), EvalInput::read(&b).unwrap()]).unwrap();
    let w = input::merge_shards(vec![EvalInput::read(&whole).unwrap()]).unwrap();
    assert_eq!(m.len(), 1);
    assert_eq!(m[0].files.len(), 2);
    assert_eq!(m[0].eval.overall, w[0].eval.overall);
    assert_eq!(m[0].eval.per_scenario, w[0].eval.per_scenario);
    assert_eq!(m[0].eval.interactive, w[0].eval.interactive);
    let i = m[0].eval.interactive.as_ref().unwrap();
    assert_eq!((i.summary.clips, i.unknown_clips, i.threshold_m), (2, 2, 1.0));
    let ids: Vec<&str> = m[0].eval.clips.iter().map(|c| c.id.as_str()).collect();
    assert_eq!(ids, ["c0", "c1", "c2", "c3", "c4", "c5"]);
    // A missing shard is an error that names the files.
    let err = input::merge_shards(vec![EvalInput::read(&a).unwrap()]).unwrap_err().to_string();
    assert!(err.contains("missing") && err.contains("eval.json"), "{err}");
}

#[test]
fn rows_seeds_tables_claims_and_figure() {
    let d = tempfile::tempdir().unwrap();
    let e = d.path().join("eval");
    // Seeds 0 and 1 of the headline rows; everything else once.
    for (seed, off) in [(0u64, 0.0), (1, 0.1)] {
        write_row(&e, &format!("none{seed}"), "none", false, None, (0, 0), seed, 1.0 + off, None);
        write_row(&e, &format!("lat{seed}"), "latent", false, Some("pred"), (5, 2), seed, 0.8 + off, None);
        write_row(&e, &format!("lcd{seed}"), "latent", true, Some("pred"), (5, 2), seed, 1.2 + off, None);
    }
    write_row(&e, "lwm0", "lwm0", false, Some("gt"), (0, 0), 0, 0.9, None);
    write_row(&e, "lwm0rl", "lwm0", true, Some("gt"), (0, 0), 0, 0.95, None);
    write_row(&e, "latgt", "latent", false, Some("gt"), (5, 2), 0, 0.5, None);
    write_row(&e, "latgtrl", "latent", true, Some("gt"), (5, 2), 0, 0.4, None);
    for (kb, ade) in [((1, 2), 0.8), ((3, 2), 0.6), ((5, 1), 0.55)] {
        write_row(&e, &format!("k{}b{}", kb.0, kb.1), "latent", false, Some("gt"), kb, 0, ade, None);
    }
    let out = d.path().join("RESULTS.md");
    let figs = d.path().join("results");
    let cfg = Config::default();
    let summary = run(&ReportArgs {
        inputs: &[e.clone()],
        out: &out,
        figures: &figs,
        config: &cfg,
        config_name: "test",
        timings: None,
    })
    .unwrap();
    assert!(summary.contains("13 evaluations"), "{summary}");
    // The same None rows trained for more steps (20 vs 10) become the matched-budget row, which
    // the claims then compare against: LCDrive (1.25) loses to None (1.05) but beats the matched
    // None (1.55).
    for seed in [0u64, 1] {
        let p = write_row(
            &e,
            &format!("nonem{seed}"),
            "none",
            false,
            None,
            (0, 0),
            seed,
            1.5 + 0.1 * seed as f64,
            None,
        );
        let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        v["model"]["train_steps"] = json!(20);
        std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
    }
    let summary = run(&ReportArgs {
        inputs: &[e.clone()],
        out: &out,
        figures: &figs,
        config: &cfg,
        config_name: "test",
        timings: None,
    })
    .unwrap();
    assert!(summary.contains("15 evaluations"), "{summary}");
    let md = std::fs::read_to_string(&out).unwrap();
    // Two-seed rows show mean ± s.d.: None 1.05 ± 0.0707.
    assert!(md.contains("| ∅ (None) |  |  | 1.050 ± 0.071 |"), "{md}");
    assert!(md.contains("| ∅ (None), matched steps |  |  | 1.550 ± 0.071 |"), "{md}");
    assert!(md.contains("| 0, 1 | 20 | 1.762 |"), "{md}");
    assert!(md.contains("| Latent CoT* | ✓ | ✓ | **0.400** |"), "{md}");
    assert!(md.contains("| Text CoT |  |  | – |"), "{md}");
    // The interactive subset (c0, c3): Shifted(d) has ADE d there too; every row has 2 clips.
    assert!(
        md.contains("| **Interactive** (2) | 0.900 | 0.500 | 0.400 | 1.050 ± 0.071 | – | 1.250 ± 0.071 |"),
        "{md}"
    );
    assert!(md.contains("| 1.050 ± 0.071 | **0.000 ± 0.000** | [1.000, 1.100] | 2 | 0, 1 | 10 |"), "{md}");
    assert!(
        md.contains("Interactive: the 2 of 6 clips") && md.contains("2 clips of unknown dependence"),
        "{md}"
    );
    for row in ["LWM0-only*", "Latent CoT*", "Latent CoT (LCDrive)", "Reasoning Quality", "K=3 B=2"] {
        assert!(md.contains(row), "{row} missing:\n{md}");
    }
    // Reasoning tokens of (5, 2) with M = 2: 1 + 2 + 2·(1 + 5·12) = 125.
    assert!(md.contains("| 5 | 2 | 125 |"), "{md}");
    let claims = claims::check(&Results::new(
        input::merge_shards(
            find_eval_files(&[e]).unwrap().iter().map(|f| EvalInput::read(f).unwrap()).collect(),
        )
        .unwrap(),
        (5, 2),
    ));
    let verdict = |needle: &str| claims.iter().find(|c| c.claim.contains(needle)).unwrap().verdict;
    use claims::Verdict::*;
    assert_eq!(verdict("Latent CoT* beats LWM0-only*"), Holds);
    assert_eq!(verdict("RL helps"), Holds); // −0.1 vs +0.05
    assert_eq!(verdict("LCDrive beats None"), Holds);
    assert_eq!(verdict("no RL) beats None"), Holds);
    assert_eq!(verdict("Deeper"), Holds); // 0.8, 0.6, 0.5 over K = 1, 3, 5
    assert_eq!(verdict("Wider"), Holds); // (5,1) 0.55 > (5,2) 0.5
    assert_eq!(verdict("Every latent-CoT budget"), Holds); // all < 0.9
    assert_eq!(verdict("final action beats"), Holds);
    // The rest of §4.2 and App. B: no Text CoT row here; RL on LWM0-only* worsens ADE by 0.05
    // (no gain holds); RL lowers Latent CoT*'s Reasoning Quality 1.0 → 0.9, leaves alignment and
    // diversity equal; LCDrive (1.25) is worse than Latent CoT (0.85).
    assert_eq!(verdict("LCDrive beats Text CoT"), NotEvaluated);
    let text = claims.iter().find(|c| c.claim.contains("on par with Text CoT")).unwrap();
    assert!(text.evidence.contains("rows not evaluated: Text CoT"), "{}", text.evidence);
    assert_eq!(verdict("RL gives the non-reasoning"), Holds);
    assert_eq!(verdict("RL improves proposal quality"), Holds);
    assert_eq!(verdict("RL improves reasoning-action alignment"), Inconclusive);
    assert_eq!(verdict("RL slightly reduces reasoning diversity"), Inconclusive);
    assert_eq!(verdict("RL on predicted LWM improves"), Fails);
    let nogain = claims.iter().find(|c| c.claim.contains("RL gives the non-reasoning")).unwrap();
    assert!(
        nogain.evidence.contains("difference +0.050 [+0.050, +0.050] (band ±0.045)"),
        "{}",
        nogain.evidence
    );
    assert!(claims.iter().all(|c| c.paper.contains('“')), "every claim quotes the paper");
    let lcd = claims.iter().find(|c| c.claim.contains("LCDrive beats None")).unwrap();
    // Seeds 0 and 1 resampled: the row's interval spans the two seeds; the paired difference is
    // the same 0.2 m at both seeds, so its interval is that point.
    assert!(lcd.evidence.contains("LCDrive 1.250 [1.200, 1.300] vs None (matched)"), "{}", lcd.evidence);
    assert!(
        lcd.evidence.contains("difference -0.300 [-0.300, -0.300] m (10 vs 20 training steps)"),
        "{}",
        lcd.evidence
    );
    // The efficiency curve is written and linked.
    assert!(figs.join("efficiency.png").is_file());
    assert!(md.contains("](results/efficiency.png)"), "{md}");
}

/// Write the eval.json of a privileged planner with ADE `d` on every clip.
fn write_privileged(dir: &Path, name: &str, agents: bool, seed: u64, steps: u64, d: f64) -> PathBuf {
    let p = write_row(dir, name, "none", false, None, (0, 0), seed, d, None);
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    let o = v.as_object_mut().unwrap();
    o.remove("model");
    let inputs = if agents { "ego-agents" } else { "ego" };
    o.insert(
        "planner".into(),
        json!(format!("privileged ({})", if agents { "ego + agents" } else { "ego" })),
    );
    o.insert(
        "privileged".into(),
        json!({"run": format!("/runs/{name}"), "step": steps, "inputs": inputs, "run_seed": seed}),
    );
    std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
    p
}

/// The privileged pairs become reference rows and the headroom section: per training budget,
/// the paired gap and the verdict on "≥ 20 % better on the interactive clips" (25 % at 10 steps:
/// met; 10 % at 20 steps: not met), seeds as members of one row.
#[test]
fn headroom_section_gives_the_gap_and_the_verdict() {
    let d = tempfile::tempdir().unwrap();
    let e = d.path().join("eval");
    for seed in [0u64, 1] {
        write_privileged(&e, &format!("pe{seed}"), false, seed, 10, 1.0);
        write_privileged(&e, &format!("pa{seed}"), true, seed, 10, 0.75);
        write_row(&e, &format!("none{seed}"), "none", false, None, (0, 0), seed, 1.2, None);
    }
    write_privileged(&e, "pe20", false, 0, 20, 1.0);
    write_privileged(&e, "pa20", true, 0, 20, 0.9);
    let out = d.path().join("RESULTS.md");
    let cfg = Config::default();
    let args = ReportArgs {
        inputs: &[e.clone()],
        out: &out,
        figures: &d.path().join("results"),
        config: &cfg,
        config_name: "test",
        timings: None,
    };
    let summary = run(&args).unwrap();
    assert!(
        summary.contains("headroom: interactive ADE ego 1.000 [1.000, 1.000] vs ego + agents 0.750"),
        "{summary}"
    );
    assert!(summary.contains("25.0 % better (target ≥ 20 %) — met"), "{summary}");
    assert!(summary.contains("(20 steps): 10.0 % better (target ≥ 20 %) — not met"), "{summary}");
    let md = std::fs::read_to_string(&out).unwrap();
    assert!(md.contains("## What the world knowledge is worth here"), "{md}");
    assert!(
        md.contains("| privileged (ego + agents, 10 steps) | GT ego + agent history | 10 | 0, 1 | 0.750 [0.750, 0.750] | 0.750 [0.750, 0.750] | 2 |"),
        "{md}"
    );
    assert!(md.contains("| None | cameras + ego history | 10 | 0, 1 | 1.200 [1.200, 1.200] |"), "{md}");
    assert!(md.contains("-0.250 [-0.250, -0.250] m over all clips"), "{md}");
    assert!(
        md.contains(
            "Target ≥ 20 %: **met** (ADE(ego + agents) − 0.8 · ADE(ego) on the interactive clips: -0.050"
        ),
        "{md}"
    );
    assert!(md.contains("Target ≥ 20 %: **not met**"), "{md}");
    // Reference rows too, and not "other rows".
    assert!(md.contains("| privileged (ego, 20 steps) | 1.000 |"), "{md}");
    assert!(!md.contains("## Other rows"), "{md}");
    let res = Results::new(
        input::merge_shards(
            find_eval_files(&[e]).unwrap().iter().map(|f| EvalInput::read(f).unwrap()).collect(),
        )
        .unwrap(),
        (5, 2),
    );
    let hs = headroom::check(&res);
    assert_eq!(hs.len(), 2);
    assert_eq!(hs[0].ego.members.len(), 2);
    assert_eq!(
        hs.iter().map(|h| h.verdict).collect::<Vec<_>>(),
        [headroom::Verdict::Met, headroom::Verdict::NotMet]
    );
}

/// LWM0-only* against None per seed, at Stage 0's steps (10: 5 % better, not enough) and at the
/// matched budget (20: 20 % better on every interactive clip, beyond any number of errors).
#[test]
fn gt_lwm0_check_per_seed_and_budget() {
    let d = tempfile::tempdir().unwrap();
    let e = d.path().join("eval");
    let set_steps = |p: PathBuf, steps: u64| {
        let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        v["model"]["train_steps"] = json!(steps);
        std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
    };
    for seed in [0u64, 1] {
        write_row(&e, &format!("none{seed}"), "none", false, None, (0, 0), seed, 1.0, None);
        write_row(&e, &format!("lwm0{seed}"), "lwm0", false, Some("gt"), (0, 0), seed, 0.95, None);
        let p = write_row(&e, &format!("nonem{seed}"), "none", false, None, (0, 0), seed, 1.0, None);
        set_steps(p, 20);
        let p = write_row(&e, &format!("lwm0m{seed}"), "lwm0", false, Some("gt"), (0, 0), seed, 0.8, None);
        set_steps(p, 20);
    }
    let inputs = find_eval_files(&[e]).unwrap().iter().map(|f| EvalInput::read(f).unwrap()).collect();
    let res = Results::new(input::merge_shards(inputs).unwrap(), (5, 2));
    let checks = headroom::lwm0_check(&res);
    let got: Vec<(u64, u64, bool)> = checks.iter().map(|c| (c.seed, c.steps, c.met)).collect();
    assert_eq!(got, [(0, 10, false), (1, 10, false), (0, 20, true), (1, 20, true)]);
    for c in &checks {
        let want = if c.steps == 10 { 0.05 } else { 0.2 };
        assert!((c.relative - want).abs() < 1e-9, "{c:?}");
        assert!((c.diff.estimate + want).abs() < 1e-9, "{c:?}");
    }
}

/// With Stage 0 + Stage 1 = 20 steps a None run at 20 steps is the matched row and a longer one
/// beside it (30 steps, first seed only) the tokens-matched row, which Latent CoT meets on that
/// seed; without a run at 20 steps the longest is the matched row and Table 1 has no tokens row.
#[test]
fn a_longer_baseline_is_the_tokens_matched_row() {
    let d = tempfile::tempdir().unwrap();
    let e = d.path().join("eval");
    let set_steps = |p: &Path, n: u64| {
        let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap();
        v["model"]["train_steps"] = json!(n);
        std::fs::write(p, serde_json::to_string(&v).unwrap()).unwrap();
    };
    for seed in [0u64, 1] {
        write_row(&e, &format!("none{seed}"), "none", false, None, (0, 0), seed, 1.0, None);
        set_steps(&write_row(&e, &format!("nonem{seed}"), "none", false, None, (0, 0), seed, 0.9, None), 20);
        write_row(
            &e,
            &format!("lat{seed}"),
            "latent",
            false,
            Some("pred"),
            (5, 2),
            seed,
            0.8 + 0.1 * seed as f64,
            None,
        );
    }
    set_steps(&write_row(&e, "nonet0", "none", false, None, (0, 0), 0, 0.7, None), 30);
    let mut cfg = Config::default();
    (cfg.train.stage0.steps, cfg.train.stage1.steps) = (10, 10);
    let out = d.path().join("RESULTS.md");
    let report = |cfg: &Config| {
        run(&ReportArgs {
            inputs: &[e.clone()],
            out: &out,
            figures: &d.path().join("results"),
            config: cfg,
            config_name: "test",
            timings: None,
        })
        .unwrap();
        std::fs::read_to_string(&out).unwrap()
    };
    let md = report(&cfg);
    assert!(md.contains("| ∅ (None), matched steps |  |  | 0.900 ± 0.000 |"), "{md}");
    assert!(md.contains("| ∅ (None), matched tokens |  |  | **0.700** |"), "{md}");
    assert!(md.contains("Matched tokens: None trained for 30 steps"), "{md}");
    // On seed 0 only: Latent CoT 0.8 against 0.7 (and the matched None's 0.9).
    assert!(md.contains("On seed 0: None (matched tokens) 0.700"), "{md}");
    assert!(md.contains("difference (Latent CoT − None) +0.100"), "{md}");
    assert!(md.contains("None at matched steps 0.900"), "{md}");
    cfg.train.stage1.steps = 11;
    let md = report(&cfg);
    assert!(!md.contains("Matched tokens:"), "{md}");
    assert!(!md.contains("matched tokens |"), "{md}");
    assert!(md.contains("| ∅ (None), matched steps |  |  | **0.700** |"), "{md}");
}

/// An ablated evaluation of the latent* row is its own row, paired with the row's own reasoning:
/// one that costs a constant 0.3 m, one that changes nothing and one that helps get their
/// verdicts; none of them enters Table 1; the final action beats its proposals by 0.5 m.
#[test]
fn usage_ablations_are_paired_with_the_row_they_ablate() {
    let d = tempfile::tempdir().unwrap();
    let mut files = Vec::new();
    for seed in [0, 1] {
        let own = write_row(
            d.path(),
            &format!("s1/{seed}/own"),
            "latent",
            false,
            Some("gt"),
            (5, 2),
            seed,
            1.0,
            None,
        );
        files.push(own);
        for (ab, ade) in [("lwm0", 1.3), ("swap-proposals", 1.0), ("teacher-proposals", 0.8)] {
            // The same run and LWM source as the row it ablates: only the ablation tells them apart.
            let p = write_row(
                d.path(),
                &format!("s1/{seed}/{ab}"),
                "latent",
                false,
                Some("gt"),
                (5, 2),
                seed,
                ade,
                None,
            );
            let mut v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            v["model"]["ablation"] = json!(ab);
            std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
            files.push(p);
        }
    }
    let inputs = files.iter().map(|f| EvalInput::read(f).unwrap()).collect();
    let res = Results::new(input::merge_shards(inputs).unwrap(), (5, 2));
    assert_eq!(res.rows.len(), 4);
    let star = res.table1(Table1Row::LatentStar).unwrap();
    assert!(matches!(star.kind, RowKind::Model { ablation: None, .. }));
    assert!((star.ade().mean() - 1.0).abs() < 1e-9);
    assert!(res.others().is_empty() && res.sweep().len() == 1);
    let us = usage::check(&res);
    assert_eq!(us.len(), 1);
    assert_eq!(us[0].name, "Latent CoT*");
    let got: Vec<(Ablation, f64, f64)> =
        us[0].ablated.iter().map(|a| (a.ablation, a.diff.unwrap().lo, a.diff.unwrap().hi)).collect();
    let want = [(Ablation::Lwm0, 0.3), (Ablation::SwapProposals, 0.0), (Ablation::TeacherProposals, -0.2)];
    assert_eq!(got.len(), 3);
    for ((a, lo, hi), (wa, w)) in got.iter().zip(want) {
        assert_eq!(*a, wa);
        assert!((lo - w).abs() < 1e-9 && (hi - w).abs() < 1e-9, "{a:?}: [{lo}, {hi}] vs {w}");
    }
    let g = us[0].over_proposals.unwrap();
    assert!((g.estimate + 0.5).abs() < 1e-9);
    let md = usage::markdown(&res);
    assert!(md.contains("seeds 0, 1"), "{md}");
    assert!(md.contains("| every LWM_{t+1} replaced by LWM₀ (`lwm0`) | 1.300 [1.300, 1.300] | +0.300 [+0.300, +0.300] | costs ADE: the action reads it |"), "{md}");
    assert!(
        md.contains(
            "(`swap-proposals`) | 1.000 [1.000, 1.000] | +0.000 [+0.000, +0.000] | no clear difference |"
        ),
        "{md}"
    );
    assert!(md.contains("| -0.200 [-0.200, -0.200] | helps |"), "{md}");
    assert!(md.contains("the final action beats its proposals"), "{md}");
    assert!(!md.contains("other-clip-lwm"), "an ablation not evaluated has no line: {md}");
    assert!(usage::markdown(&Results::new(vec![], (5, 2))).starts_with("Not evaluated"));
}
