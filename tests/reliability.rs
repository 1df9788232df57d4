//! What happens around a run, through the binary on `configs/tiny.toml`: one writer per
//! directory, a stop request that checkpoints and resumes exactly, `--set` keys a command does
//! not read, a `data synth` cut short, and `report` beside a committed RESULTS.md.
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{lcdrive, ok};

fn tiny() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.toml").display().to_string()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A running `lcdrive`, killed if the test fails before waiting for it (a command that should
/// have been refused would otherwise run on after the test).
struct Running(Option<Child>);

impl Running {
    fn id(&self) -> u32 {
        self.0.as_ref().unwrap().id()
    }

    fn signal(&self, sig: libc::c_int) {
        // SAFETY: kill(2) on our own unreaped child.
        assert_eq!(unsafe { libc::kill(self.id() as libc::pid_t, sig) }, 0);
    }

    /// Wait at most `secs` (then fail: a command that should have been refused ran on).
    fn finish(mut self, secs: u64, what: &str) -> Output {
        let t = Instant::now();
        while self.0.as_mut().unwrap().try_wait().unwrap().is_none() {
            assert!(t.elapsed() < Duration::from_secs(secs), "{what}: still running after {secs} s");
            std::thread::sleep(Duration::from_millis(20));
        }
        self.0.take().unwrap().wait_with_output().unwrap()
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(c) = self.0.as_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn spawn(args: &[&str]) -> Running {
    let c = Command::new(env!("CARGO_BIN_EXE_lcdrive"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    Running(Some(c))
}

fn until(what: &str, secs: u64, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < Duration::from_secs(secs), "waited {secs} s for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A small synthetic benchmark (with cameras) and its codebook under `root`.
fn synth_and_codebook(root: &Path) -> (PathBuf, PathBuf) {
    let (data, cb) = (root.join("data"), root.join("codebook.safetensors"));
    let cfg = tiny();
    ok(&["data", "synth", "--config", &cfg, "--set", "data.test_clips=0", "--out", s(&data)]);
    ok(&["codebook", "fit", "--config", &cfg, "--data", s(&data), "--out-file", s(&cb)]);
    (data, cb)
}

/// A second `train` (or any writer) on a directory in use is refused with the holder's pid and
/// command; once the holder is killed (-9), its lock is free and a resume goes ahead. Two
/// `reproduce` jobs on one directory likewise.
#[test]
fn a_directory_in_use_refuses_a_second_writer_by_name() {
    let root = tempfile::tempdir().unwrap();
    let (data, _) = synth_and_codebook(root.path());
    let (cfg, run) = (tiny(), root.path().join("lwm"));
    let long = ["--set", "lwm.pretrain.steps=1000000", "--set", "lwm.pretrain.checkpoint_every=5"];
    let train = |extra: &[&str]| -> Vec<String> {
        let mut a: Vec<String> = ["train", "lwm", "--config", &cfg, "--data", s(&data), "--out", s(&run)]
            .map(String::from)
            .to_vec();
        a.extend(extra.iter().map(|x| x.to_string()));
        a
    };
    let args = train(&long);
    let first = spawn(&strs(&args));
    until("the first writer's lock", 60, || lcdrive::lock::holder(&run).unwrap().is_some());
    until("a checkpoint", 60, || run.join("checkpoints").read_dir().is_ok_and(|mut d| d.next().is_some()));
    let mut resume = long.to_vec();
    resume.push("--resume");
    let second = spawn(&strs(&train(&resume))).finish(60, "second train");
    let e = stderr(&second);
    assert_eq!(second.status.code(), Some(1), "{e}");
    assert!(
        e.contains(&format!("pid {}", first.id())) && e.contains("train lwm") && e.contains("in use"),
        "{e}"
    );
    // Another command on the same directory too.
    let other = ["eval", "--config", &cfg, "--data", s(&data), "--planner", "gt", "--out", s(&run)];
    let e = stderr(&spawn(&other).finish(60, "eval into a training run"));
    assert!(e.contains(&format!("pid {}", first.id())), "{e}");
    // kill -9: the kernel drops the lock with the process.
    first.signal(libc::SIGKILL);
    first.finish(10, "the killed writer");
    let done = ["--set", "lwm.pretrain.steps=10", "--set", "lwm.pretrain.checkpoint_every=5", "--resume"];
    let third = spawn(&strs(&train(&done))).finish(120, "resume");
    assert!(third.status.success(), "{}", stderr(&third));
    assert!(stderr(&third).contains("resumed lwm"), "{}", stderr(&third));

    let job = root.path().join("job");
    let reproduce = ["reproduce", "--config", &cfg, "--out", s(&job), "--set", "reproduce.seeds=1"];
    let first = spawn(&reproduce);
    until("the job's lock", 60, || lcdrive::lock::holder(&job).unwrap().is_some());
    let second = spawn(&reproduce).finish(60, "second reproduce");
    let e = stderr(&second);
    assert_eq!(second.status.code(), Some(1), "{e}");
    assert!(e.contains(&format!("pid {}", first.id())) && e.contains("reproduce"), "{e}");
    first.signal(libc::SIGKILL);
    first.finish(10, "the killed job");
}

/// Checkpoint steps of a run.
fn steps(run: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("step_"))
        .collect();
    v.sort();
    v
}

/// metrics.jsonl without its timing fields.
fn log_lines(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            let m = v.as_object_mut().unwrap();
            m.remove("backward_s");
            m.remove("tokens_per_s");
            v
        })
        .collect()
}

/// SIGTERM (as a preempting scheduler sends it) and SIGINT (Ctrl-C) during training: the step
/// in progress finishes, a checkpoint is written, the exit status is 75 and says so; `--resume`
/// then ends with the checkpoints (byte for byte) and the log of an uninterrupted run.
#[test]
fn a_stopped_stage_checkpoints_and_resumes_exactly() {
    let root = tempfile::tempdir().unwrap();
    let (data, cb) = synth_and_codebook(root.path());
    let cfg = tiny();
    let train = |out: &Path, resume: bool| -> Vec<String> {
        let mut a: Vec<String> = [
            "train",
            "stage0",
            "--config",
            &cfg,
            "--data",
            s(&data),
            "--codebook",
            s(&cb),
            "--out",
            s(out),
            "--set",
            "train.stage0.steps=150",
            "--set",
            "train.stage0.log_every=5",
            "--set",
            "train.stage0.checkpoint_every=50",
        ]
        .map(String::from)
        .to_vec();
        if resume {
            a.push("--resume".into());
        }
        a
    };
    let args = strs;
    let straight = root.path().join("straight");
    ok(&args(&train(&straight, false)));
    let cut = root.path().join("cut");
    for (sig, name, after) in [(libc::SIGTERM, "SIGTERM", 0), (libc::SIGINT, "SIGINT", 60)] {
        let child = spawn(&args(&train(&cut, after > 0)));
        // Signal once the run has logged a step past `after` (mid-way between its checkpoints).
        until("a logged step", 120, || {
            std::fs::read_to_string(cut.join("metrics.jsonl"))
                .is_ok_and(|t| t.lines().filter(|l| l.contains("\"loss\"")).count() * 5 > after + 5)
        });
        child.signal(sig);
        let o = child.finish(120, "the stopped stage");
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(75), "{e}");
        assert!(e.contains(name) && e.contains("checkpoint") && e.contains("--resume"), "{e}");
        let last = steps(&cut).pop().unwrap();
        assert!(e.contains(&last), "{e}");
        assert!(last != "step_0000050" && last != "step_0000100", "stopped on a scheduled step: {last}");
    }
    ok(&args(&train(&cut, true)));
    assert_eq!(steps(&cut), steps(&straight));
    for st in steps(&straight) {
        let w =
            |r: &Path| std::fs::read(r.join("checkpoints").join(&st).join("weights.safetensors")).unwrap();
        assert!(w(&cut) == w(&straight), "{st}: the resumed weights differ");
    }
    assert_eq!(log_lines(&cut), log_lines(&straight));
}

/// `eval --run R` builds the model from R: a `--set` of a model key that differs is refused,
/// naming the key and the run's value; a training key on `sim` is a warning naming it.
#[test]
fn a_set_key_the_command_does_not_read_is_named() {
    let root = tempfile::tempdir().unwrap();
    let (data, cb) = synth_and_codebook(root.path());
    let (cfg, run) = (tiny(), root.path().join("s0"));
    let two = ["--set", "train.stage0.steps=2"];
    let mut a = vec!["train", "stage0", "--config", &cfg, "--data", s(&data), "--codebook", s(&cb)];
    a.extend(["--out", s(&run)]);
    a.extend(two);
    ok(&a);
    let out = root.path().join("eval");
    let eval = |extra: &[&str]| {
        let mut a =
            vec!["eval", "--config", &cfg, "--data", s(&data), "--planner", "model", "--run", s(&run)];
        a.extend(["--out", s(&out), "--latency", "0", "--limit", "2"]);
        a.extend(extra);
        lcdrive(&a)
    };
    let o = eval(&["--set", "model.decoder.hidden_size=128"]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("model.decoder.hidden_size") && e.contains("= 64") && e.contains("run.json"), "{e}");
    assert!(!out.join("eval.json").exists());
    // The run's own values, and what eval reads, pass without a word.
    let o = eval(&[
        "--set",
        "model.decoder.hidden_size=64",
        "--set",
        "train.stage0.steps=2",
        "--set",
        "eval.samples=2",
    ]);
    assert!(o.status.success() && !stderr(&o).contains("warning: `--set"), "{}", stderr(&o));
    let sim = root.path().join("sim");
    let mut a =
        vec!["sim", "--config", &cfg, "--data", s(&data), "--planner", "constant-velocity", "--limit", "1"];
    a.extend(["--out", s(&sim), "--set", "train.stage0.lr=0.5"]);
    let o = lcdrive(&a);
    let e = stderr(&o);
    assert!(o.status.success(), "{e}");
    assert!(e.contains("warning: `--set train.stage0.lr=0.5` is not read by `lcdrive sim`"), "{e}");
}

/// A `data synth` killed part-way leaves shards and `synth.incomplete` but no manifest (also
/// when it was replacing an earlier dataset); rerun into the same directory it starts again and
/// ends with the dataset an uncut run writes, byte for byte.
#[test]
fn a_cut_synth_restarts_and_ends_with_a_manifest() {
    let root = tempfile::tempdir().unwrap();
    let cfg = tiny();
    let synth = |out: &Path, seed: &str| -> Vec<String> {
        ["data", "synth", "--config", &cfg, "--set", "data.train_clips=320", "--set", "data.val_clips=16"]
            .iter()
            .map(|x| x.to_string())
            .chain(["--set", "data.test_clips=0", "--seed", seed, "--out", s(out)].map(String::from))
            .collect()
    };
    let args = strs;
    let full = root.path().join("full");
    ok(&args(&synth(&full, "0")));
    let cut = root.path().join("cut");
    let kill_after_a_shard = |out: &Path, seed: &str| {
        let child = spawn(&args(&synth(out, seed)));
        // The old manifest gone and a new shard written (an earlier dataset's shards go first).
        until("a new shard without a manifest", 120, || {
            !out.join("manifest.json").exists()
                && std::fs::read_dir(out.join("train")).is_ok_and(|d| {
                    d.filter_map(|e| e.ok()).any(|e| e.file_name().to_string_lossy().starts_with("shard_"))
                })
        });
        child.signal(libc::SIGKILL);
        child.finish(10, "killed synth");
        assert!(out.join("synth.incomplete").is_file(), "no marker in {}", out.display());
        assert!(!out.join("manifest.json").exists(), "a cut synth left a manifest in {}", out.display());
    };
    kill_after_a_shard(&cut, "0");
    ok(&args(&synth(&cut, "0")));
    let (mut a, mut b) = (common::file_bytes(&full), common::file_bytes(&cut));
    for f in [&mut a, &mut b] {
        f.remove(Path::new(".lcdrive.lock"));
    }
    assert!(a.keys().eq(b.keys()), "{:?} vs {:?}", a.keys(), b.keys());
    assert!(a == b, "the rerun differs from an uncut synth");
    // Replacing a dataset: the old manifest goes before any new shard is written.
    kill_after_a_shard(&full, "1");
}

/// `report` does not replace a RESULTS.md outside a directory lcdrive writes (a committed one in
/// the repository root) unless `--force`; in a job's directory it does.
#[test]
fn report_keeps_a_results_file_it_did_not_write() {
    let root = tempfile::tempdir().unwrap();
    let cfg = tiny();
    let (data, _) = synth_and_codebook(root.path());
    let ev = root.path().join("job").join("eval-gt");
    ok(&["eval", "--config", &cfg, "--data", s(&data), "--planner", "gt", "--out", s(&ev)]);
    let repo = root.path().join("repo");
    std::fs::create_dir_all(&repo).unwrap();
    std::fs::write(repo.join("RESULTS.md"), "committed\n").unwrap();
    // From the "repository root": no --out is refused by clap, `--out .` by the overwrite check.
    let report = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_lcdrive"))
            .args(["report", "--config", &cfg, s(&ev)])
            .args(args)
            .current_dir(&repo)
            .output()
            .unwrap()
    };
    let o = report(&[]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("--out <OUT>"), "{e}");
    let o = report(&["--out", "."]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(e.contains("RESULTS.md") && e.contains("--force"), "{e}");
    assert_eq!(std::fs::read_to_string(repo.join("RESULTS.md")).unwrap(), "committed\n");
    assert!(!repo.join("results").exists(), "a refused report writes no figures");
    ok(&["report", "--config", &cfg, s(&ev), "--out", s(&repo), "--force"]);
    assert!(std::fs::read_to_string(repo.join("RESULTS.md")).unwrap().contains("| gt |"));
    // In a directory an lcdrive command wrote (the eval's), no --force is needed.
    let out = ev.join("RESULTS.md");
    std::fs::write(&out, "old\n").unwrap();
    ok(&["report", "--config", &cfg, s(&ev), "--out", s(&ev)]);
    assert!(std::fs::read_to_string(&out).unwrap().contains("| gt |"));
}
