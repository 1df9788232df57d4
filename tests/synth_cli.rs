//! End to end: `lcdrive data synth` then `lcdrive data inspect` on the built binary.
use std::process::Command;

fn lcdrive() -> Command {
    Command::new(env!("CARGO_BIN_EXE_lcdrive"))
}

fn synth(out: &std::path::Path, seed: u64) {
    let st = lcdrive()
        .args(["data", "synth", "--config", "configs/tiny.toml", "--set", "camera.enabled=false"])
        .args(["--seed", &seed.to_string(), "--out"])
        .arg(out)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .status()
        .unwrap();
    assert!(st.success(), "synth failed");
}

fn shard_bytes(dir: &std::path::Path) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    for split in ["train", "val"] {
        let mut files: Vec<_> =
            std::fs::read_dir(dir.join(split)).unwrap().map(|e| e.unwrap().path()).collect();
        files.sort();
        out.extend(files.iter().map(|f| std::fs::read(f).unwrap()));
    }
    out
}

#[test]
fn synth_then_inspect_and_determinism() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tmp.path().join("a");
    let b = tmp.path().join("b");
    let c = tmp.path().join("c");
    synth(&a, 5);
    synth(&b, 5);
    synth(&c, 6);
    let out = lcdrive().args(["data", "inspect", "--data"]).arg(&a).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    println!("{text}");
    assert!(
        text.contains("split train: 48 clips")
            && text.contains("split val: 16 clips")
            && text.contains("split test: 16 clips"),
        "{text}"
    );
    assert!(text.contains("all validated") && text.contains("General Driving"), "{text}");
    // The agent-dependence table of each split, as the manifest records it.
    assert_eq!(text.matches("agent dependence (expert ADE").count(), 3, "{text}");
    assert!(text.contains("interactive: > 1 m"), "{text}");
    let overall: Vec<&str> = text.lines().filter(|l| l.trim_start().starts_with("Overall")).collect();
    assert_eq!(overall.len(), 3, "{text}");
    assert!(
        overall[0].split_whitespace().nth(1) == Some("48")
            && overall[1].split_whitespace().nth(1) == Some("16"),
        "{text}"
    );
    let m = lcdrive::data::Manifest::read(&a).unwrap();
    let val = m.splits["val"].agent_dependence.as_ref().expect("recorded");
    let pct = format!("{:.0} %", 100.0 * val.overall.interactive.unwrap());
    assert!(overall[1].contains(&pct), "{pct} in {}", overall[1]);
    // Another threshold from the config.
    let out = lcdrive()
        .args(["data", "inspect", "--set", "eval.interactive_threshold_m=0.25", "--data"])
        .arg(&a)
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stdout).contains("interactive: > 0.25 m"));
    // Same seed: byte-identical shards; another seed: different ones.
    assert_eq!(shard_bytes(&a), shard_bytes(&b));
    assert_ne!(shard_bytes(&a), shard_bytes(&c));
    // Re-running into an existing dataset replaces it; a foreign non-empty directory is refused.
    synth(&a, 5);
    assert_eq!(shard_bytes(&a), shard_bytes(&b));
    let foreign = tmp.path().join("foreign");
    std::fs::create_dir(&foreign).unwrap();
    std::fs::write(foreign.join("notes.txt"), "mine").unwrap();
    let out = lcdrive()
        .args(["data", "synth", "--config", "configs/tiny.toml", "--out"])
        .arg(&foreign)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("refusing to overwrite"));
}

#[test]
fn inspect_refuses_implausible_values_and_takes_the_limits_from_the_config() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    // A finite, positive, but impossible agent length (a unit or encoding error).
    let mut clip = lcdrive::data::fixtures::toy_clip("long", 8.0, 0.0, None);
    clip.agents[0].states[20][3] = 4e19;
    let mut m = lcdrive::data::Manifest::new("test", 0, serde_json::json!({}), vec![]);
    let mut w = lcdrive::data::ShardWriter::new(&dir, "val");
    w.write(&[clip]).unwrap();
    let (s, info) = w.finish();
    m.splits.insert(s, info);
    m.write(&dir).unwrap();
    let out = lcdrive().args(["data", "inspect", "--data"]).arg(&dir).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "accepted an agent 4e19 m long");
    assert!(
        err.contains("clip long")
            && err.contains("agent_states")
            && err.contains("4e19")
            && err.contains("data.limits.max_size"),
        "{err}"
    );
    let out = lcdrive()
        .args(["data", "inspect", "--set", "data.limits.max_size=1e20", "--data"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // A clip without a simulator behind it has no agent dependence: said so, not made up.
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("agent dependence: unknown for all 1 clips"), "{text}");
}
