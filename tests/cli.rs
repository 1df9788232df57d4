//! The command-line grammar, through `Cli` (no command runs): every argument has help text, and
//! each misuse the old grammar let through to run-time checks (or accepted) is refused by clap
//! with a message naming the flag.
use clap::{CommandFactory, Parser};
use lcdrive::cli::Cli;

fn walk(cmd: &clap::Command, path: &str, missing: &mut Vec<String>) {
    for a in cmd.get_arguments() {
        let id = a.get_id().as_str();
        if id == "help" || id == "version" {
            continue;
        }
        if a.get_help().is_none() && a.get_long_help().is_none() {
            missing.push(format!("{path} {id}"));
        }
    }
    for sub in cmd.get_subcommands() {
        if sub.get_about().is_none() && sub.get_long_about().is_none() {
            missing.push(format!("{path} {} (subcommand)", sub.get_name()));
        }
        walk(sub, &format!("{path} {}", sub.get_name()), missing);
    }
}

#[test]
fn every_argument_and_subcommand_has_help() {
    Cli::command().debug_assert();
    let mut missing = Vec::new();
    walk(&Cli::command(), "lcdrive", &mut missing);
    assert!(missing.is_empty(), "no help text: {missing:#?}");
}

/// The error clap gives for `args`, which must not parse.
fn refused(args: &[&str]) -> String {
    let argv = std::iter::once("lcdrive").chain(args.iter().copied());
    match Cli::try_parse_from(argv) {
        Ok(c) => panic!("`lcdrive {}` parsed: {c:?}", args.join(" ")),
        Err(e) => e.to_string(),
    }
}

fn parses(args: &[&str]) -> Cli {
    let argv = std::iter::once("lcdrive").chain(args.iter().copied());
    Cli::try_parse_from(argv).unwrap_or_else(|e| panic!("`lcdrive {}`: {e}", args.join(" ")))
}

const RUN: [&str; 4] = ["--data", "d", "--out", "o"];

fn train(stage: &str, extra: &[&str]) -> Vec<&'static str> {
    let mut v: Vec<&str> = vec!["train", stage.to_string().leak()];
    v.extend(RUN);
    v.extend(extra.iter().map(|s| &*s.to_string().leak()));
    v
}

#[test]
fn a_stage_takes_only_its_own_flags() {
    for (stage, flag, value) in [
        ("lwm", "--variant", "none"),
        ("lwm", "--codebook", "cb"),
        ("vit", "--init", "r"),
        ("stage1", "--variant", "none"),
        ("stage1", "--vit-dir", "v"),
        ("stage2", "--lwm-dir", "l"),
        ("stage2", "--teacher", "t"),
        ("stage2", "--vit-dir", "v"),
        ("privileged", "--codebook", "cb"),
        ("privileged", "--variant", "none"),
        ("stage0", "--inputs", "ego"),
        ("stage0", "--teacher", "t"),
    ] {
        let mut extra = match stage {
            "stage0" => vec!["--codebook", "cb"],
            "stage1" => vec!["--codebook", "cb", "--init", "r"],
            "stage2" => vec!["--init", "r"],
            "privileged" => vec!["--inputs", "ego"],
            _ => vec![],
        };
        extra.extend([flag, value]);
        let e = refused(&train(stage, &extra));
        assert!(e.contains(&format!("unexpected argument '{flag}'")), "train {stage} {flag}: {e}");
    }
    // Stage 0's variants are its own; --vit-dir and --init exclude each other.
    let e = refused(&train("stage0", &["--codebook", "cb", "--variant", "latent"]));
    assert!(e.contains("--variant") && e.contains("none, lwm0, text"), "{e}");
    let e = refused(&train("stage0", &["--codebook", "cb", "--vit-dir", "v", "--init", "r"]));
    assert!(e.contains("--vit-dir") && e.contains("--init"), "{e}");
    // The old spelling is gone.
    let e = refused(&["train", "--stage", "0", "--data", "d", "--out", "o"]);
    assert!(e.contains("--stage"), "{e}");
}

#[test]
fn required_options_are_required_by_clap() {
    for (args, flag) in [
        (train("stage0", &[]), "--codebook"),
        (train("stage1", &["--codebook", "cb"]), "--init"),
        (train("stage1", &["--init", "r"]), "--codebook"),
        (train("stage2", &[]), "--init"),
        (train("privileged", &[]), "--inputs"),
        (vec!["train", "lwm", "--out", "o"], "--data"),
        (vec!["train", "lwm", "--data", "d"], "--out"),
        (vec!["eval", "--data", "d", "--out", "o", "--planner", "model"], "--run"),
        (vec!["eval", "--data", "d", "--out", "o", "--planner", "file"], "--predictions"),
        (vec!["eval", "--data", "d", "--out", "o", "--planner", "codebook-gt"], "--codebook"),
        (vec!["sim", "--data", "d", "--out", "o", "--planner", "model"], "--run"),
        (vec!["reproduce", "--out", "o"], "--config"),
        (vec!["report", "runs/demo/eval"], "--out"),
        (vec!["data", "inspect"], "--data"),
    ] {
        let e = refused(&args);
        assert!(e.contains("required") && e.contains(flag), "{args:?}: {e}");
    }
}

#[test]
fn one_grammar_for_data_out_threads_and_device() {
    // The dataset is `--data`, never positional.
    assert!(refused(&["data", "inspect", "d"]).contains("unexpected argument 'd'"));
    assert!(refused(&["viz", "clip", "d", "--id", "x", "--out-file", "p.png"])
        .contains("unexpected argument 'd'"));
    parses(&["data", "inspect", "--data", "d"]);
    // `--out` is a directory; commands writing one file say `--out-file`.
    for args in [
        &["codebook", "fit", "--data", "d", "--out", "cb.safetensors"][..],
        &["text-tokenizer", "fit", "--data", "d", "--out", "t.json"],
        &["predictions", "from-export", "x.json", "--out", "p.safetensors"],
        &["viz", "clip", "--data", "d", "--id", "x", "--out", "p.png"],
        &["weights", "inspect", "hf", "--inputs", "i", "--out", "o.safetensors"],
        &["report", "e", "--out", "RESULTS.md", "--figures", "results"],
    ] {
        let e = refused(args);
        assert!(e.contains("unexpected argument '--out'") || e.contains("'--figures'"), "{args:?}: {e}");
    }
    parses(&["codebook", "fit", "--data", "d", "--out-file", "cb.safetensors"]);
    parses(&["viz", "eval", "runs/x/eval.json", "--data", "d", "--out", "o"]);
    assert!(refused(&["viz", "run", "e", "--data", "d", "--out", "o"]).contains("'run'"));
    // --threads is global and positive; --device is typed and on the commands that compute.
    let c = parses(&["--threads", "3", "eval", "--data", "d", "--out", "o", "--planner", "gt"]);
    assert_eq!(c.threads.map(|n| n.get()), Some(3));
    let c = parses(&["train", "stage2", "--data", "d", "--out", "o", "--init", "r", "--threads", "1"]);
    assert_eq!(c.threads.map(|n| n.get()), Some(1));
    assert!(refused(&["--threads", "0", "data", "inspect", "--data", "d"]).contains("--threads"));
    for args in [
        train("lwm", &["--device", "cuda:1"]),
        vec!["eval", "--data", "d", "--out", "o", "--planner", "gt", "--device", "cpu"],
        vec!["sim", "--data", "d", "--out", "o", "--planner", "expert", "--device", "auto"],
        vec!["reproduce", "--config", "c.toml", "--out", "o", "--device", "cuda"],
        vec!["weights", "init", "--device", "cpu"],
        vec!["weights", "inspect", "hf", "--device", "cpu"],
    ] {
        parses(&args);
    }
    let e = refused(&train("lwm", &["--device", "gpu"]));
    assert!(e.contains("--device") && e.contains("cpu, cuda:N or auto"), "{e}");
    assert!(refused(&["data", "inspect", "--data", "d", "--device", "cpu"]).contains("'--device'"));
}

/// `--device` stands for `--set model.device=…`, after the config file and the other `--set`s.
#[test]
fn device_overrides_the_config() {
    let Cli { command: lcdrive::cli::Command::Eval { cfg, .. }, .. } = parses(&[
        "eval",
        "--config",
        concat!(env!("CARGO_MANIFEST_DIR"), "/configs/paper.toml"),
        "--set",
        "model.device=cpu",
        "--device",
        "cuda:1",
        "--set",
        "model.dtype=f32",
        "--data",
        "d",
        "--out",
        "o",
        "--planner",
        "gt",
    ]) else {
        panic!("not eval")
    };
    assert_eq!(cfg.load().unwrap().model.device, lcdrive::config::DeviceSpec::Cuda(1));
}
