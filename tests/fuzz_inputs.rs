//! Seeded mutation fuzzing of the files the crate parses: a clip shard (safetensors), a dataset's
//! `manifest.json` and a config TOML. Each case applies 1–3 byte mutations (flip, overwrite with
//! a byte that means something to the format, insert, delete, truncate) to a valid file and hands
//! the result to the reader, and checks:
//!
//! - no panic (each case runs under `catch_unwind`), no hang (each case must finish within
//!   [`CASE_LIMIT`] on a worker thread the test watches);
//! - a mutated file is only accepted if the mutation kept it valid, where "valid" means the reader
//!   returned exactly what the bytes say and ignored nothing that carries data:
//!   - shard: the file is, tensor for tensor (name, dtype, shape, bytes) and metadata entry for
//!     metadata entry (the `lcdrive` JSON compared as JSON values), the canonical shard of the
//!     clips the reader returned (`encode_shard` of them). A flipped bit in a float, a changed
//!     rationale character or a tab in the header's padding pass (the file is a valid shard of
//!     those clips, or of the same clips), and so does a rank change of the integer map tensors,
//!     which the reader reads flat (see [`structure`]); a decoder that skipped a tensor, misread a shape or
//!     returned clips the bytes do not hold would not. Behind the manifest's sha256, every changed
//!     shard must be rejected (checked through `Dataset::load_split` on some of the cases);
//!   - manifest: the file parsed as plain JSON equals the accepted `Manifest` serialised (so no
//!     field is dropped or defaulted), and if the dataset then loads, every split's clips equal
//!     the original's (the shards did not change; a manifest can only point at them);
//!   - config: every value the file sets is the value the loaded `Config` holds at that key
//!     (integers and floats compared as numbers); comments and whitespace cannot matter.
//!
//! `LCDRIVE_FUZZ_CASES=N` runs N cases per file (default [`DEFAULT_CASES`]; shards get 3 N), e.g.
//! `LCDRIVE_FUZZ_CASES=100000 cargo test --release --test fuzz_inputs -- --nocapture` for a long
//! run; a failure prints the file, the case and its mutations, and `LCDRIVE_FUZZ_SEED` changes
//! the seed (default 0).
use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use lcdrive::config::Config;
use lcdrive::data::fixtures::toy_clip;
use lcdrive::data::shard::{decode_shard, encode_shard};
use lcdrive::data::{Clip, Dataset, Manifest, ShardWriter};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use safetensors::SafeTensors;

const DEFAULT_CASES: usize = 2000;
/// Generous: a case takes well under a millisecond; this only has to tell a hang from a slow CI.
const CASE_LIMIT: Duration = Duration::from_secs(5);

/// Bytes that mean something to JSON, TOML or safetensors headers, and extremes.
const INTERESTING: &[u8] = b"\x00\xff\x7f\x80 \t\n\r\"\\{}[],:=.#-+0123456789eEtfn'";

/// What one case did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Outcome {
    /// The mutations gave back the original bytes.
    Unchanged,
    Rejected,
    /// Accepted, and the reader returned what the original holds.
    AcceptedSame,
    /// Accepted with other contents that the bytes do say (checked by the oracle).
    AcceptedChanged,
}

fn cases() -> usize {
    std::env::var("LCDRIVE_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(DEFAULT_CASES)
}

fn base_seed() -> u64 {
    std::env::var("LCDRIVE_FUZZ_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(0)
}

/// 1–3 random mutations of `orig`; positions fall in `hot` (a byte range) with probability 0.6.
fn mutate(orig: &[u8], hot: std::ops::Range<usize>, rng: &mut ChaCha8Rng) -> (Vec<u8>, Vec<String>) {
    let mut b = orig.to_vec();
    let mut log = Vec::new();
    for _ in 0..rng.random_range(1..=3) {
        if b.is_empty() {
            b.push(INTERESTING[rng.random_range(0..INTERESTING.len())]);
            log.push("insert into empty".to_string());
            continue;
        }
        let pos = if rng.random_bool(0.6) && hot.end.min(b.len()) > hot.start {
            rng.random_range(hot.start..hot.end.min(b.len()))
        } else {
            rng.random_range(0..b.len())
        };
        let byte = |rng: &mut ChaCha8Rng| {
            if rng.random_bool(0.5) {
                INTERESTING[rng.random_range(0..INTERESTING.len())]
            } else {
                rng.random()
            }
        };
        match rng.random_range(0..6) {
            0 => {
                let bit = 1u8 << rng.random_range(0..8);
                b[pos] ^= bit;
                log.push(format!("flip bit {bit:#04x} at {pos}"));
            }
            1 | 2 => {
                let v = byte(rng);
                log.push(format!("set {pos} from {:#04x} to {v:#04x}", b[pos]));
                b[pos] = v;
            }
            3 => {
                let n = rng.random_range(1..=4);
                let ins: Vec<u8> = (0..n).map(|_| byte(rng)).collect();
                log.push(format!("insert {ins:?} at {pos}"));
                b.splice(pos..pos, ins);
            }
            4 => {
                let end = (pos + rng.random_range(1..=8)).min(b.len());
                log.push(format!("delete {pos}..{end}"));
                b.drain(pos..end);
            }
            _ => {
                log.push(format!("truncate to {pos}"));
                b.truncate(pos);
            }
        }
    }
    (b, log)
}

/// Run `n` cases of `check` on a worker thread, each under `catch_unwind` and a time limit.
/// Returns the outcome counts; panics (listing them) if any case panicked or broke the oracle.
fn fuzz<F>(name: &str, n: usize, check: F) -> BTreeMap<Outcome, usize>
where
    F: Fn(usize, &mut Vec<String>) -> Result<Outcome, String> + Send + 'static,
{
    enum Msg {
        Start(usize),
        Done(usize, Result<Outcome, String>),
    }
    let (tx, rx) = mpsc::channel();
    let worker = std::thread::spawn(move || {
        for i in 0..n {
            if tx.send(Msg::Start(i)).is_err() {
                return;
            }
            let mut log = Vec::new();
            let r = catch_unwind(AssertUnwindSafe(|| check(i, &mut log)));
            let r = match r {
                Ok(Ok(o)) => Ok(o),
                Ok(Err(e)) => Err(format!("{e} (mutations: {log:?})")),
                Err(p) => {
                    let msg = p
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_default();
                    Err(format!("panicked: {msg} (mutations: {log:?})"))
                }
            };
            if tx.send(Msg::Done(i, r)).is_err() {
                return;
            }
        }
    });
    let mut counts = BTreeMap::new();
    let mut failures = Vec::new();
    let t = Instant::now();
    for _ in 0..n {
        let Ok(Msg::Start(i)) = rx.recv() else { panic!("{name}: the fuzz worker stopped") };
        match rx.recv_timeout(CASE_LIMIT) {
            Ok(Msg::Done(j, r)) => {
                assert_eq!(i, j);
                match r {
                    Ok(o) => *counts.entry(o).or_insert(0) += 1,
                    Err(e) => failures.push(format!("{name} case {i} (seed {}): {e}", base_seed())),
                }
            }
            Ok(Msg::Start(_)) => unreachable!("one case at a time"),
            Err(_) => {
                panic!("{name} case {i} (seed {}): no result within {CASE_LIMIT:?} (hang?)", base_seed())
            }
        }
    }
    worker.join().unwrap();
    println!("{name}: {n} cases in {:.2} s: {counts:?}", t.elapsed().as_secs_f64());
    assert!(failures.is_empty(), "{} failing cases:\n{}", failures.len(), failures.join("\n"));
    counts
}

fn rng_for(name: &str, i: usize) -> ChaCha8Rng {
    let h = name.bytes().fold(0xcbf29ce484222325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100000001b3));
    ChaCha8Rng::seed_from_u64(base_seed() ^ h ^ (i as u64).wrapping_mul(0x9E3779B97F4A7C15))
}

/// Clips that use every part of the format: map with a hole, cameras, agents, rationale; no map,
/// no agents, no rationale.
fn fixture_clips() -> Vec<Clip> {
    let mut a = toy_clip("a", 8.0, 0.0, Some((1, 2, 3)));
    a.map.as_mut().unwrap().polygons[0].holes.push(vec![(1.0, 1.0), (2.0, 1.0), (2.0, 2.0)]);
    let mut b = toy_clip("b", 5.0, 0.1, None);
    b.map = None;
    b.rationale = None;
    b.agents.clear();
    let mut c = toy_clip("c", 0.0, 0.0, None);
    c.rationale = Some("keep lane at about 5 m/s".into());
    vec![a, b, c]
}

/// A safetensors file as data: every tensor (dtype, shape, bytes) and metadata entry, the
/// `lcdrive` entry parsed as JSON. Independent of header formatting and tensor order. The reader
/// takes the integer map tensors (`map_ring_len`, `map_poly_rings`) as flat lists whatever their
/// rank (a `[]` scalar reads as `[1]`), so for them only the element count is kept: a rank change
/// there reads the same numbers and cannot change a clip.
type Structure = (BTreeMap<String, (String, Vec<usize>, Vec<u8>)>, BTreeMap<String, serde_json::Value>);

fn structure(bytes: &[u8]) -> Option<Structure> {
    let st = SafeTensors::deserialize(bytes).ok()?;
    let (_, header) = SafeTensors::read_metadata(bytes).ok()?;
    let tensors = st
        .tensors()
        .into_iter()
        .map(|(n, t)| {
            let flat = n.ends_with(".map_ring_len") || n.ends_with(".map_poly_rings");
            let shape = if flat { vec![t.shape().iter().product()] } else { t.shape().to_vec() };
            (n, (format!("{:?}", t.dtype()), shape, t.data().to_vec()))
        })
        .collect();
    let meta = header
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .map(|(k, v)| {
            let j = if k == "lcdrive" {
                serde_json::from_str(&v).unwrap_or(serde_json::Value::String(v))
            } else {
                serde_json::Value::String(v)
            };
            (k, j)
        })
        .collect();
    Some((tensors, meta))
}

#[test]
fn shard_reader_survives_mutations() {
    let clips = fixture_clips();
    let orig = encode_shard("val", &clips).unwrap();
    assert_eq!(decode_shard(&orig, "orig").unwrap().1, clips);
    let header_end = 8 + u64::from_le_bytes(orig[..8].try_into().unwrap()) as usize;
    // Shards decode fastest and have the most structure: three times the cases.
    let n = 3 * cases();
    let counts = fuzz("shard", n, move |i, log| {
        let mut rng = rng_for("shard", i);
        let (bytes, l) = mutate(&orig, 0..header_end, &mut rng);
        *log = l;
        if bytes == orig {
            return Ok(Outcome::Unchanged);
        }
        let Ok((_, got)) = decode_shard(&bytes, "mutated") else { return Ok(Outcome::Rejected) };
        // Equal clips could still hide a byte the decoder skipped: the structural check covers
        // accepted files whether or not their clips changed.
        let s = structure(&bytes).ok_or("accepted bytes that safetensors itself rejects")?;
        let split =
            s.1.get("lcdrive").and_then(|m| m.get("split")).and_then(|v| v.as_str()).ok_or("no split")?;
        let canonical =
            encode_shard(split, &got).map_err(|e| format!("accepted clips do not re-encode: {e:#}"))?;
        if structure(&canonical) != Some(s) {
            return Err("accepted a shard that is not the canonical shard of the clips it returned".into());
        }
        Ok(if got == clips { Outcome::AcceptedSame } else { Outcome::AcceptedChanged })
    });
    // The mutations reach past the header check often enough to mean something.
    assert!(counts.get(&Outcome::Rejected).copied().unwrap_or(0) > n / 4, "{counts:?}");
    assert!(counts.get(&Outcome::AcceptedChanged).copied().unwrap_or(0) > 0, "{counts:?}");
}

/// A dataset directory of the fixture clips (two shards of val, one of train).
fn dataset(dir: &Path) -> Vec<(String, Vec<Clip>)> {
    let clips = fixture_clips();
    let mut m = Manifest::new("fuzz", 3, serde_json::json!({"k": 1, "x": [0.5, "s"]}), vec!["wide".into()]);
    let mut splits = Vec::new();
    for (split, cs) in [("train", &clips[..1]), ("val", &clips[..])] {
        let mut w = ShardWriter::new(dir, split);
        for ch in cs.chunks(2) {
            w.write(ch).unwrap();
        }
        let (s, info) = w.finish();
        m.splits.insert(s, info);
        splits.push((split.to_string(), cs.to_vec()));
    }
    m.write(dir).unwrap();
    splits
}

#[test]
fn manifest_and_checksummed_shards_survive_mutations() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().to_path_buf();
    let splits = dataset(&dir);
    let mpath = dir.join("manifest.json");
    let orig = std::fs::read(&mpath).unwrap();
    let orig_manifest = orig.clone();
    let n = cases();
    let dir2 = dir.clone();
    let splits2 = splits.clone();
    fuzz("manifest", n, move |i, log| {
        let mut rng = rng_for("manifest", i);
        let (bytes, l) = mutate(&orig, 0..orig.len(), &mut rng);
        *log = l;
        if bytes == orig {
            return Ok(Outcome::Unchanged);
        }
        std::fs::write(&mpath, &bytes).unwrap();
        let Ok(m) = Manifest::read(&dir2) else { return Ok(Outcome::Rejected) };
        let plain: serde_json::Value = serde_json::from_slice(&bytes)
            .map_err(|e| format!("accepted a manifest that is not JSON: {e}"))?;
        if plain != serde_json::to_value(&m).unwrap() {
            return Err(
                "the accepted manifest is not what the JSON says (a field dropped or defaulted)".into()
            );
        }
        let ds = Dataset { dir: dir2.clone(), manifest: m, limits: Default::default() };
        let mut same = true;
        for (split, want) in &splits2 {
            if let Ok(got) = ds.load_split(split) {
                if &got != want {
                    return Err(format!("split {split} loads other clips through a mutated manifest"));
                }
            } else {
                same = false;
            }
        }
        Ok(if same { Outcome::AcceptedSame } else { Outcome::AcceptedChanged })
    });
    // Behind the checksums every changed shard is rejected, whatever the change.
    std::fs::write(dir.join("manifest.json"), &orig_manifest).unwrap();
    let ds = Dataset::open(&dir).unwrap();
    let shard = dir.join(&ds.manifest.splits["val"].shards[0].file);
    let orig = std::fs::read(&shard).unwrap();
    let header_end = 8 + u64::from_le_bytes(orig[..8].try_into().unwrap()) as usize;
    let want = splits[1].1.clone();
    fuzz("checksummed shard", (n / 10).max(50), move |i, log| {
        let mut rng = rng_for("checksummed shard", i);
        let (bytes, l) = mutate(&orig, 0..header_end, &mut rng);
        *log = l;
        std::fs::write(&shard, &bytes).unwrap();
        match ds.load_split("val") {
            Ok(got) if bytes == orig && got == want => Ok(Outcome::Unchanged),
            Ok(_) => Err("a changed shard passed the manifest's checksum".into()),
            Err(_) if bytes == orig => Err("the unchanged dataset no longer loads".into()),
            Err(_) => Ok(Outcome::Rejected),
        }
    });
}

/// Every leaf of `set` (a parsed TOML file) is in `full` (the loaded config, serialised) with the
/// same value; integers and floats compare as numbers. Returns the first key that differs.
fn leaves_match(set: &toml::Value, full: &toml::Value, key: &str) -> Result<(), String> {
    use toml::Value as V;
    match (set, full) {
        (V::Table(s), V::Table(f)) => {
            for (k, v) in s {
                let sub = if key.is_empty() { k.clone() } else { format!("{key}.{k}") };
                let fv = f.get(k).ok_or_else(|| format!("key `{sub}` accepted but not in the config"))?;
                leaves_match(v, fv, &sub)?;
            }
            Ok(())
        }
        (V::Array(s), V::Array(f)) if s.len() == f.len() => {
            s.iter().zip(f).enumerate().try_for_each(|(i, (a, b))| leaves_match(a, b, &format!("{key}[{i}]")))
        }
        (V::Integer(a), V::Float(b)) | (V::Float(b), V::Integer(a)) if *a as f64 == *b => Ok(()),
        (V::Float(a), V::Float(b)) if a.is_nan() && b.is_nan() => Ok(()),
        (a, b) if a == b => Ok(()),
        (a, b) => Err(format!("key `{key}`: the file says {a}, the loaded config holds {b}")),
    }
}

#[test]
fn config_parser_survives_mutations() {
    let text = std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.toml")).unwrap();
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("c.toml");
    let orig_cfg =
        Config::load(Some(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.toml")), &[]).unwrap();
    fuzz("config", cases(), move |i, log| {
        let mut rng = rng_for("config", i);
        let (bytes, l) = mutate(&text, 0..text.len(), &mut rng);
        *log = l;
        if bytes == text {
            return Ok(Outcome::Unchanged);
        }
        std::fs::write(&path, &bytes).unwrap();
        let Ok(cfg) = Config::load(Some(&path), &[]) else { return Ok(Outcome::Rejected) };
        let s = std::str::from_utf8(&bytes).map_err(|_| "accepted a config that is not UTF-8")?;
        let set: toml::Table =
            toml::from_str(s).map_err(|e| format!("accepted a config that is not TOML: {e}"))?;
        let full = toml::Value::try_from(&cfg).unwrap();
        leaves_match(&toml::Value::Table(set), &full, "")?;
        Ok(if cfg == orig_cfg { Outcome::AcceptedSame } else { Outcome::AcceptedChanged })
    });
    // `--set KEY=VALUE` strings: no panic, no hang (what a value means is the TOML check above).
    let sets: Vec<Vec<u8>> = ["train.stage0.steps=12", "vla.k=2", "model.decoder.hidden_size=64", "seed=7"]
        .iter()
        .map(|s| s.as_bytes().to_vec())
        .collect();
    fuzz("--set", cases() / 4, move |i, log| {
        let mut rng = rng_for("--set", i);
        let orig = &sets[i % sets.len()];
        let (bytes, l) = mutate(orig, 0..orig.len(), &mut rng);
        *log = l;
        let s = String::from_utf8_lossy(&bytes).into_owned();
        Ok(if Config::load(None, &[s]).is_ok() { Outcome::AcceptedChanged } else { Outcome::Rejected })
    });
}

/// The predictions reader (`eval --planner file`): no panic, no hang, and an accepted file holds
/// exactly the tensors the reader's result re-encodes to (its metadata entries are optional, so
/// only the tensors are compared; the ids are checked against the `clip_ids` JSON).
#[test]
fn predictions_reader_survives_mutations() {
    use lcdrive::eval::predictions::Predictions;
    use safetensors::tensor::Dtype;
    let clips = fixture_clips();
    let p = Predictions {
        planner: "fuzz".into(),
        ids: clips.iter().map(|c| c.id.clone()).collect(),
        trajectories: clips.iter().map(|c| vec![c.future_poses(); 2]).collect(),
        proposals: clips.iter().map(|c| vec![vec![c.future_poses()[..10].to_vec(); 2]; 2]).collect(),
    };
    let orig = p.encode(Dtype::F32).unwrap();
    let header_end = 8 + u64::from_le_bytes(orig[..8].try_into().unwrap()) as usize;
    fuzz("predictions", cases(), move |i, log| {
        let mut rng = rng_for("predictions", i);
        let (bytes, l) = mutate(&orig, 0..header_end, &mut rng);
        *log = l;
        if bytes == orig {
            return Ok(Outcome::Unchanged);
        }
        let Ok(got) = Predictions::decode(&bytes, "mutated", "stem") else { return Ok(Outcome::Rejected) };
        let s = structure(&bytes).ok_or("accepted bytes that safetensors itself rejects")?;
        let dtype = if s.0["trajectories"].0 == "F64" { Dtype::F64 } else { Dtype::F32 };
        let again = structure(&got.encode(dtype).map_err(|e| format!("does not re-encode: {e:#}"))?).unwrap();
        if again.0 != s.0 {
            return Err("accepted tensors other than those the reader returned".into());
        }
        let ids: Vec<String> = serde_json::from_str(s.1["clip_ids"].as_str().unwrap()).unwrap();
        if ids != got.ids {
            return Err("ids differ from `clip_ids`".into());
        }
        Ok(if got == p { Outcome::AcceptedSame } else { Outcome::AcceptedChanged })
    });
}
