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
    let out = lcdrive().args(["data", "inspect"]).arg(&a).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    println!("{text}");
    assert!(text.contains("split train: 48 clips") && text.contains("split val: 16 clips"), "{text}");
    assert!(text.contains("all validated") && text.contains("General Driving"), "{text}");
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
