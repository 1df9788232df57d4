//! `eval --planner file`: predictions made elsewhere, scored by this crate. The `eval --export`
//! output of a planner (references through the binary, a trained latent-CoT run through the
//! library), converted by `predictions from-export`, scores to exactly the planner's own rows; the
//! report tables it beside them; bad files and flags are clear errors.
mod common;

use common::{eval_dataset, lcdrive, ok};

use std::path::Path;

use lcdrive::config::{Config, LwmSource};
use lcdrive::data::Split;
use lcdrive::eval::evaluate::{run, EvalArgs, EvalFile, EvalPlanner};
use lcdrive::eval::predictions::Predictions;
use lcdrive::eval::ClipMetrics;
use lcdrive::model::sequence::Variant;
use lcdrive::train::stages::{run_sft, SftArgs};
use safetensors::tensor::Dtype;

fn fails(args: &[&str]) -> String {
    let o = lcdrive(args);
    assert!(!o.status.success(), "lcdrive {args:?} succeeded");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn read(path: &Path) -> EvalFile {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// The metrics of two evaluations' rows are identical (not close: equal), clip by clip.
fn same_rows(a: &[ClipMetrics], b: &[ClipMetrics]) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        let key = |r: &ClipMetrics| {
            (r.index, r.id.clone(), r.scenario.clone(), r.samples, r.ade, r.min_ade, r.fde, r.corner_dist)
        };
        assert_eq!(key(x), key(y));
        let rates = |r: &ClipMetrics| (r.offroad_2_5, r.offroad_5_0, r.coll_2_5, r.coll_5_0);
        assert_eq!(rates(x), rates(y), "clip {}", x.id);
        assert_eq!((&x.sample_ade, x.reasoning), (&y.sample_ade, y.reasoning), "clip {}", x.id);
    }
}

#[test]
fn exports_of_reference_planners_score_the_same_through_the_binary() {
    let t = tempfile::tempdir().unwrap();
    let (data, runs) = (t.path().join("data"), t.path().join("runs"));
    eval_dataset(&data);
    let d = data.to_str().unwrap();
    let p = |name: &str| runs.join(name).to_str().unwrap().to_string();
    let cb = p("cb.safetensors");
    ok(&["codebook", "fit", "--data", d, "--out-file", &cb, "--set", "codebook.k=24"]);
    for (planner, extra) in [("constant-velocity", vec![]), ("codebook-gt", vec!["--codebook", cb.as_str()])]
    {
        let (own, export, preds, file) = (
            p(planner),
            p(&format!("{planner}.json")),
            p(&format!("{planner}.safetensors")),
            p(&format!("file-{planner}")),
        );
        let mut a = vec![
            "eval",
            "--data",
            d,
            "--planner",
            planner,
            "--out",
            &own,
            "--export",
            &export,
            "--seed",
            "3",
        ];
        a.extend(&extra);
        ok(&a);
        let out = ok(&["predictions", "from-export", &export, "--out-file", &preds]);
        assert!(out.contains(&format!("12 clips × 6 samples (planner `{planner}")), "{out}");
        let tables = ok(&["eval", "--data", d, "--planner", "file", "--predictions", &preds, "--out", &file]);
        assert!(tables.contains(&format!("| file:{planner}")), "{tables}");
        let (a, b) = (read(&Path::new(&own).join("eval.json")), read(&Path::new(&file).join("eval.json")));
        same_rows(&a.eval.clips, &b.eval.clips);
        assert_eq!((a.eval.overall, a.eval.per_scenario), (b.eval.overall, b.eval.per_scenario));
        let src = b.predictions.unwrap();
        assert!(src.file.ends_with(format!("{planner}.safetensors")) && src.sha256.len() == 64);
        assert_eq!(b.eval.clips[0].extras["trajectories"].as_array().unwrap().len(), 6);
    }
    // `lcdrive report` tables the file rows beside the planners' own.
    let md = p("RESULTS.md");
    ok(&["report", runs.to_str().unwrap(), "--out", runs.to_str().unwrap()]);
    let md = std::fs::read_to_string(&md).unwrap();
    for row in ["| constant-velocity |", "| file:constant-velocity |", "| file:codebook-gt (k=24) |"] {
        assert!(md.contains(row), "{row} missing from RESULTS.md:\n{md}");
    }

    // A file of the whole split serves --limit and --shard; one of 5 clips cannot score 12.
    let cv = p("constant-velocity.safetensors");
    ok(&[
        "eval",
        "--data",
        d,
        "--planner",
        "file",
        "--predictions",
        &cv,
        "--limit",
        "4",
        "--shard",
        "1/2",
        "--out",
        &p("x"),
    ]);
    let part = p("part.json");
    ok(&["eval", "--data", d, "--planner", "gt", "--limit", "5", "--export", &part, "--out", &p("y")]);
    ok(&["predictions", "from-export", &part, "--out-file", &p("part.safetensors"), "--name", "mine"]);
    let e = fails(&[
        "eval",
        "--data",
        d,
        "--planner",
        "file",
        "--predictions",
        &p("part.safetensors"),
        "--out",
        &p("z"),
    ]);
    assert!(
        e.contains("part.safetensors: no predictions for 7 of the 12 clips") && e.contains("val5, val6"),
        "{e}"
    );
    let e = fails(&[
        "eval",
        "--data",
        d,
        "--split",
        "train",
        "--planner",
        "file",
        "--predictions",
        &cv,
        "--out",
        &p("z"),
    ]);
    assert!(
        e.contains("constant-velocity.safetensors: 12 clip ids are not in split `train`")
            && e.contains("val0"),
        "{e}"
    );
    // Flags.
    let e = fails(&["eval", "--data", d, "--planner", "file", "--out", &p("z")]);
    assert!(e.contains("--predictions <PREDICTIONS>"), "{e}");
    let e = fails(&["eval", "--data", d, "--planner", "gt", "--predictions", &cv, "--out", &p("z")]);
    assert!(e.contains("--predictions is for --planner file (got --planner gt)"), "{e}");
    let e = fails(&["predictions", "from-export", &cv, "--out-file", &p("z.safetensors")]);
    assert!(e.contains("constant-velocity.safetensors"), "{e}");
    // A file whose trajectories are in map coordinates.
    let mut world = Predictions::read(Path::new(&cv)).unwrap();
    world.trajectories[2].iter_mut().flatten().for_each(|q| q.x += 250.0);
    world.write(Path::new(&p("world.safetensors")), Dtype::F32).unwrap();
    let e = fails(&[
        "eval",
        "--data",
        d,
        "--planner",
        "file",
        "--predictions",
        &p("world.safetensors"),
        "--out",
        &p("z"),
    ]);
    assert!(
        e.contains("world.safetensors: trajectories of clip val2, sample 0, step 1")
            && e.contains("rig frame at t0"),
        "{e}"
    );
}

#[test]
fn a_latent_run_round_trips_with_its_samples_and_proposals() {
    let root = tempfile::tempdir().unwrap();
    let r = root.path();
    let cfg =
        Config::load(Some(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.toml")), &[]).unwrap();
    let data = r.join("data");
    lcdrive::world::synth::synth(&cfg, &data).unwrap();
    let cb = r.join("codebook.safetensors");
    lcdrive::codebook::run_fit(&cfg, &data, &cb, None).unwrap();
    let train = |stage: u8, variant: Variant, out: &str, init: Option<&Path>| {
        let out = r.join(out);
        let a = SftArgs { init, ..SftArgs::new(stage, variant, &data, &out, &cb) };
        run_sft(&cfg, &a).unwrap();
        out
    };
    let lwm0 = train(0, Variant::Lwm0, "s0-lwm0", None);
    let latent = train(1, Variant::Latent, "s1", Some(&lwm0));
    let eval = |planner: EvalPlanner, out: &str, export: Option<&Path>| {
        let out = r.join(out);
        let a = EvalArgs { export, limit: Some(6), ..EvalArgs::new(&data, Split::Val, planner, &out) };
        println!("{}", run(&cfg, &a).unwrap());
        read(&out.join("eval.json"))
    };
    let export = r.join("export.json");
    let own = eval(EvalPlanner::Model { run: &latent, lwm: LwmSource::Pred }, "latent", Some(&export));
    let preds = r.join("latent.safetensors");
    lcdrive::eval::predictions::run_from_export(&export, &preds, None).unwrap();
    let p = Predictions::read(&preds).unwrap();
    let (k, b) = (cfg.vla.k, cfg.vla.b);
    assert_eq!((p.samples(), p.proposals[0][0].len(), p.proposals[0][0][0].len()), (6, b, 10 * k));
    assert_ne!(p.trajectories[0][0], p.trajectories[0][1], "the samples of a clip differ (T = 0.6)");
    let file = eval(EvalPlanner::File { predictions: &preds }, "file", None);
    assert_eq!(file.eval.planner, "file:latent (pred LWM)");
    assert!(file.model.is_none() && file.cost.is_none());
    same_rows(&own.eval.clips, &file.eval.clips);
    assert!(own.eval.reasoning.is_some());
    assert_eq!((&own.eval.overall, &own.eval.reasoning), (&file.eval.overall, &file.eval.reasoning));

    // The same predictions as F32 (what a PyTorch planner writes) score within f32 rounding, and
    // a file with fewer samples than eval.samples sets the sample count.
    let mut f32s = p.clone();
    f32s.trajectories.iter_mut().for_each(|c| c.truncate(2));
    f32s.proposals.iter_mut().for_each(|c| c.truncate(2));
    f32s.planner = "two".into();
    let path = r.join("two.safetensors");
    f32s.write(&path, Dtype::F32).unwrap();
    let two = eval(EvalPlanner::File { predictions: &path }, "two", None);
    assert_eq!((two.eval.samples, two.config.eval.samples, two.eval.planner.as_str()), (2, 2, "file:two"));
    for (a, b) in own.eval.clips.iter().zip(&two.eval.clips) {
        assert_eq!(b.sample_ade.len(), 2);
        for (x, y) in a.sample_ade[..2].iter().zip(&b.sample_ade) {
            assert!((x - y).abs() < 1e-4, "clip {}: {x} vs {y}", a.id);
        }
    }
}
