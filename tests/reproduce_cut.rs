//! A cut main job finishes as if uncut: `reproduce` on `configs/tiny.toml` (cut to seconds),
//! killed with SIGKILL at seeded random moments — with all its commands, as a dying machine or a
//! scheduler's hard kill does, or alone (its commands then get SIGTERM) — and stopped once with
//! SIGTERM, rerun after each, ends with every eval.json's and closed_loop.json's numbers and
//! every weights file identical to those of an uninterrupted run in the same directory.
use std::os::unix::process::CommandExt as _;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use rand::{Rng as _, SeedableRng as _};

mod common;

const SETS: &[&str] = &[
    "data.train_clips=16",
    "data.val_clips=8",
    "data.test_clips=6",
    "lwm.pretrain.steps=8",
    "lwm.pretrain.val_every=4",
    "lwm.pretrain.checkpoint_every=4",
    "lwm.probe_steps=4",
    "train.stage0.steps=4",
    "train.stage0.log_every=1",
    "train.stage0.checkpoint_every=2",
    "train.stage1.steps=2",
    "train.stage1.checkpoint_every=2",
    "train.stage2.steps=2",
    "train.stage2.checkpoint_every=1",
    "reproduce.seeds=1",
    "reproduce.kb_sweep=[[1, 2]]",
    "reproduce.eval_shards=2",
    "reproduce.latency_clips=2",
    "reproduce.viz_per_scenario=1",
    "reproduce.jobs=2",
];

fn start(out: &Path) -> Child {
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.toml");
    let mut c = Command::new(env!("CARGO_BIN_EXE_lcdrive"));
    c.args(["reproduce", "--config"]).arg(&cfg).arg("--out").arg(out);
    for s in SETS {
        c.args(["--set", s]);
    }
    // Its own process group, so a cut can take its commands with it.
    c.process_group(0);
    c.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap()
}

fn run_to_end(out: &Path) {
    let o = start(out).wait_with_output().unwrap();
    assert!(o.status.success(), "reproduce failed:\n{}", String::from_utf8_lossy(&o.stderr));
}

/// Send `sig` to `child`, or (`group`) to its whole process group.
fn signal(child: &Child, sig: libc::c_int, group: bool) {
    let pid = child.id() as libc::pid_t;
    // SAFETY: kill(2) on our own unreaped child (and its group, which it leads).
    assert_eq!(unsafe { libc::kill(if group { -pid } else { pid }, sig) }, 0);
}

/// An evaluation's numbers: the file without the wall-clock fields of its cost.
fn numbers(p: &Path) -> serde_json::Value {
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap();
    if let Some(cost) = v.get_mut("cost").and_then(|c| c.as_object_mut()) {
        for k in ["eval_seconds", "clips_per_s", "latency"] {
            cost.remove(k);
        }
    }
    v
}

/// Every run directory under `job` whose lock a live process holds.
fn held(job: &Path) -> Vec<String> {
    common::files_where(job, &|n| n == lcdrive::lock::LOCK_FILE)
        .values()
        .filter_map(|p| lcdrive::lock::holder(p.parent().unwrap()).unwrap())
        .collect()
}

#[test]
fn a_main_job_cut_at_random_moments_ends_as_if_uncut() {
    let d = tempfile::tempdir().unwrap();
    let job = d.path().join("job");
    let t = Instant::now();
    run_to_end(&job);
    let uncut_s = t.elapsed().as_secs_f64();
    let uncut = d.path().join("uncut");
    std::fs::rename(&job, &uncut).unwrap();

    // Each attempt is cut 3–30 % of an uncut run's time after it starts: SIGKILL to the job and
    // its commands, SIGTERM to the job, SIGKILL to the job alone, in turn.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(37);
    let mut landed = 0;
    let t_cut = Instant::now();
    for attempt in 0..6 {
        let mut child = start(&job);
        let at = Duration::from_secs_f64(uncut_s * rng.random_range(0.03..0.3));
        let t = Instant::now();
        while t.elapsed() < at && child.try_wait().unwrap().is_none() {
            std::thread::sleep(Duration::from_millis(5));
        }
        if child.try_wait().unwrap().is_some() {
            break;
        }
        landed += 1;
        if attempt % 3 == 1 {
            signal(&child, libc::SIGTERM, false);
            let o = child.wait_with_output().unwrap();
            let e = String::from_utf8_lossy(&o.stderr);
            assert_eq!(o.status.code(), Some(75), "{e}");
            assert!(e.contains("SIGTERM") && e.contains("rerun"), "{e}");
            // It waited for every command it ran.
            assert_eq!(held(&job), Vec::<String>::new());
        } else {
            signal(&child, libc::SIGKILL, attempt % 3 == 0);
            child.wait().unwrap();
        }
    }
    assert!(landed >= 4, "only {landed} cuts landed before the job finished");
    run_to_end(&job);
    eprintln!(
        "uncut job {uncut_s:.1} s; cut {landed} times, the attempts and the rerun {:.1} s",
        t_cut.elapsed().as_secs_f64()
    );

    let evals = |dir: &Path| common::files_where(dir, &|n| n == "eval.json" || n == "closed_loop.json");
    let (a, b) = (evals(&uncut), evals(&job));
    assert!(a.len() > 20 && a.keys().eq(b.keys()), "{:?} vs {:?}", a.keys(), b.keys());
    for (rel, p) in &a {
        assert!(numbers(p) == numbers(&b[rel]), "{}: the cut job's numbers differ", rel.display());
    }
    let weights = |dir: &Path| common::files_where(dir, &|n| n.ends_with(".safetensors"));
    let (a, b) = (weights(&uncut), weights(&job));
    assert!(a.len() > 20 && a.keys().eq(b.keys()), "{:?} vs {:?}", a.keys(), b.keys());
    for (rel, p) in &a {
        assert!(std::fs::read(p).unwrap() == std::fs::read(&b[rel]).unwrap(), "{}: differs", rel.display());
    }
}
