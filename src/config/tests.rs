use super::*;

#[test]
fn unknown_key_names_the_path() {
    let err = Config::from_toml_str("[data]\ntrain_clipz = 3\n", "t.toml").unwrap_err();
    let msg = format!("{err:#}");
    assert!(msg.contains("data.train_clipz"), "{msg}");
    assert!(msg.contains("t.toml"), "{msg}");
}

#[test]
fn ego_box_rule_parses_and_names_the_key() {
    assert_eq!(Config::default().eval.ego_box, EgoBoxRule::Clip);
    let c = Config::from_toml_str("[eval]\nego_box = \"config\"\n", "t.toml").unwrap();
    assert_eq!(c.eval.ego_box, EgoBoxRule::Config);
    let msg = format!("{:#}", Config::from_toml_str("[eval]\nego_box = \"navsim\"\n", "t.toml").unwrap_err());
    assert!(msg.contains("eval.ego_box") && msg.contains("clip"), "{msg}");
}

#[test]
fn model_dtype_parses_and_f32_is_left_out_of_the_stored_config() {
    let d = Config::default();
    assert_eq!(d.model.dtype, ModelDtype::F32);
    // Configs stored before the key existed hash (and resume) as before.
    assert!(!toml::to_string(&d).unwrap().contains("dtype"));
    let c = Config::from_toml_str("[model]\ndtype = \"bf16\"\n", "t.toml").unwrap();
    assert_eq!(c.model.dtype.dtype(), candle_core::DType::BF16);
    assert_eq!(Config::from_toml_str(&toml::to_string(&c).unwrap(), "u").unwrap(), c);
    let msg = format!("{:#}", Config::from_toml_str("[model]\ndtype = \"f16\"\n", "t.toml").unwrap_err());
    assert!(msg.contains("model.dtype") && msg.contains("bf16"), "{msg}");
}

/// `[privileged]` parses key by key over its defaults, refuses unknown keys and bad values
/// naming them, and stays out of the stored config when default (older runs hash as before).
#[test]
fn privileged_section_parses_and_names_its_keys() {
    let d = Config::default();
    assert!(!toml::to_string(&d).unwrap().contains("privileged"));
    let c = Config::from_toml_str("[privileged]\nd = 32\nlayers = 3\n", "p.toml").unwrap();
    assert_eq!((c.privileged.d, c.privileged.layers), (32, 3));
    assert_eq!(c.privileged.agents, PrivilegedConfig::default().agents);
    assert_eq!(Config::from_toml_str(&toml::to_string(&c).unwrap(), "u").unwrap(), c);
    let mut t = toml::Table::new();
    apply_set(&mut t, "privileged.yaw_weight=0.5").unwrap();
    assert_eq!(Config::from_table(t, "x").unwrap().privileged.yaw_weight, 0.5);
    for (text, key) in [
        ("[privileged]\nwidth = 3\n", "privileged.width"),
        ("[privileged]\nd = 30\nheads = 4\n", "privileged.d"),
        ("[privileged]\nlayers = 0\n", "privileged.layers"),
        ("[privileged]\nyaw_weight = -1.0\n", "privileged.yaw_weight"),
        ("[privileged]\nlr = 0.0\n", "privileged.lr"),
    ] {
        let msg = format!("{:#}", Config::from_toml_str(text, "p.toml").unwrap_err());
        assert!(msg.contains(key) && msg.contains("p.toml"), "{msg}");
    }
}

#[test]
fn set_overrides_and_validates() {
    let mut t = toml::Table::new();
    apply_set(&mut t, "data.train_clips=7").unwrap();
    apply_set(&mut t, "seed=42").unwrap();
    let c = Config::from_table(t, "x").unwrap();
    assert_eq!(c.data.train_clips, 7);
    assert_eq!(c.seed, 42);
    let mut t = toml::Table::new();
    apply_set(&mut t, "data.shard_size=0").unwrap();
    let msg = format!("{:#}", Config::from_table(t, "x").unwrap_err());
    assert!(msg.contains("data.shard_size"), "{msg}");
}

#[test]
fn partial_tables_keep_the_enclosing_defaults() {
    let mut t = toml::Table::new();
    apply_set(&mut t, "train.stage2.batch=2").unwrap();
    apply_set(&mut t, "model.decoder.num_hidden_layers=1").unwrap();
    let c = Config::from_table(t, "x").unwrap();
    let d = Config::default();
    assert_eq!(c.train.stage2.batch, 2);
    assert_eq!(c.train.stage2.lr, d.train.stage2.lr, "Stage 2's own lr, not RunConfig's");
    assert_ne!(d.train.stage2.lr, RunConfig::default().lr);
    assert_eq!(c.model.decoder.num_hidden_layers, 1);
    assert_eq!(c.model.decoder.hidden_size, d.model.decoder.hidden_size);
    let c = Config::from_toml_str("[train.stage2]\nsteps = 5\n", "y").unwrap();
    assert_eq!((c.train.stage2.steps, c.train.stage2.lr), (5, d.train.stage2.lr));
}

#[test]
fn unknown_backbone_keys_name_the_path() {
    for (text, key) in [
        ("[model.decoder]\nhidden_sise = 64\n", "model.decoder.hidden_sise"),
        ("[model.vit]\npatch = 4\n", "model.vit.patch"),
        (
            "[model.decoder]\nrope_parameters = { rope_theta = 1.0, rope_tipe = \"default\" }\n",
            "model.decoder.rope_parameters.rope_tipe",
        ),
    ] {
        let msg = format!("{:#}", Config::from_toml_str(text, "b.toml").unwrap_err());
        assert!(msg.contains(key) && msg.contains("b.toml") && msg.contains("expected one of"), "{msg}");
    }
    let mut t = toml::Table::new();
    apply_set(&mut t, "model.vit.hiden_size=3").unwrap();
    assert!(format!("{:#}", Config::from_table(t, "x").unwrap_err()).contains("model.vit.hiden_size"));
    // Every real field is still accepted.
    let c = Config::from_toml_str(
        "[model.decoder]\nhead_dim = 16\nrope_theta = 1e6\nrope_parameters = { rope_theta = 1e6 }\n\
         initializer_range = 0.02\n[model.vit]\nuse_mask_token = false\nnum_register_tokens = 0\n",
        "ok",
    )
    .unwrap();
    assert_eq!(c.model.decoder.head_dim, Some(16));
    assert!(
        struct_fields::<Qwen3Config>().contains(&"vocab_size")
            && struct_fields::<Dinov2Config>().contains(&"use_mask_token")
    );
}

#[test]
fn data_limits_are_a_section_and_must_be_positive() {
    let c = Config::from_toml_str("[data.limits]\nmax_speed = 300.0\n", "l").unwrap();
    assert_eq!(c.data.limits.max_speed, 300.0);
    assert_eq!(c.data.limits.max_size, DataLimits::default().max_size);
    let msg = format!("{:#}", Config::from_toml_str("[data.limits]\nmax_size = 0.0\n", "l").unwrap_err());
    assert!(msg.contains("data.limits.max_size"), "{msg}");
}

#[test]
fn wrong_type_names_the_key() {
    let msg = format!("{:#}", Config::from_toml_str("[camera]\nwidth = \"wide\"\n", "c").unwrap_err());
    assert!(msg.contains("camera.width"), "{msg}");
}

#[test]
fn shipped_configs_parse() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "toml") {
            Config::load(Some(&p), &[]).unwrap_or_else(|e| panic!("{}: {e:#}", p.display()));
            n += 1;
        }
    }
    assert!(n >= 2, "expected at least tiny.toml and demo.toml in {}", dir.display());
}

fn shipped_configs() -> Vec<std::path::PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let mut v: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    v.sort();
    v
}

/// Dotted keys of a table's leaves (`train.stage0.lr`).
fn leaf_keys(t: &toml::Table, prefix: &str, out: &mut Vec<(String, toml::Value)>) {
    for (k, v) in t {
        let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
        match v {
            toml::Value::Table(t) => leaf_keys(t, &key, out),
            v => out.push((key, v.clone())),
        }
    }
}

fn value_at<'a>(t: &'a toml::Value, key: &str) -> Option<&'a toml::Value> {
    key.split('.').try_fold(t, |v, k| v.get(k))
}

#[test]
fn extends_overlays_the_base_relative_to_the_including_file() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("sub")).unwrap();
    std::fs::write(dir.path().join("base.toml"), "seed = 3\n[data]\ntrain_clips = 10\nval_clips = 5\n")
        .unwrap();
    std::fs::write(dir.path().join("sub/child.toml"), "extends = \"../base.toml\"\n[data]\nval_clips = 7\n")
        .unwrap();
    let c = Config::load(Some(&dir.path().join("sub/child.toml")), &["data.test_clips=2".into()]).unwrap();
    assert_eq!((c.seed, c.data.train_clips, c.data.val_clips, c.data.test_clips), (3, 10, 7, 2));
    // A key of the base keeps the *base's* value, not the default, when the child leaves it out.
    assert_ne!(c.data.train_clips, DataConfig::default().train_clips);
}

#[test]
fn extends_refuses_cycles_naming_the_chain() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.toml"), dir.path().join("b.toml"));
    std::fs::write(&a, "extends = \"b.toml\"\nseed = 1\n").unwrap();
    std::fs::write(&b, "extends = \"a.toml\"\n").unwrap();
    let msg = format!("{:#}", Config::load(Some(&a), &[]).unwrap_err());
    assert!(msg.contains("cycle") && msg.contains("a.toml → ") && msg.contains("b.toml → "), "{msg}");
    std::fs::write(&a, "extends = \"a.toml\"\n").unwrap();
    let msg = format!("{:#}", Config::load(Some(&a), &[]).unwrap_err());
    assert!(msg.contains("cycle"), "{msg}");
    std::fs::write(&a, "extends = 3\n").unwrap();
    let msg = format!("{:#}", Config::load(Some(&a), &[]).unwrap_err());
    assert!(msg.contains("key `extends`"), "{msg}");
    std::fs::write(&a, "extends = \"missing.toml\"\n").unwrap();
    let msg = format!("{:#}", Config::load(Some(&a), &[]).unwrap_err());
    assert!(msg.contains("missing.toml"), "{msg}");
}

#[test]
fn extends_unknown_key_names_the_file_it_is_in() {
    let dir = tempfile::tempdir().unwrap();
    let (base, child) = (dir.path().join("base.toml"), dir.path().join("child.toml"));
    std::fs::write(&base, "[train.stage0]\nstepz = 3\n").unwrap();
    std::fs::write(&child, "extends = \"base.toml\"\n").unwrap();
    let msg = format!("{:#}", Config::load(Some(&child), &[]).unwrap_err());
    assert!(msg.contains("base.toml") && msg.contains("train.stage0.stepz"), "{msg}");
    std::fs::write(&base, "").unwrap();
    std::fs::write(&child, "extends = \"base.toml\"\n[model.vit]\npatch = 4\n").unwrap();
    let msg = format!("{:#}", Config::load(Some(&child), &[]).unwrap_err());
    assert!(msg.contains("child.toml") && msg.contains("model.vit.patch"), "{msg}");
}

/// full.toml builds on demo.toml and states only what differs from it.
#[test]
fn full_states_only_what_differs_from_demo() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let own: toml::Table = toml::from_str(&std::fs::read_to_string(dir.join("full.toml")).unwrap()).unwrap();
    assert_eq!(own.get(EXTENDS).and_then(toml::Value::as_str), Some("demo.toml"));
    let demo = toml::Value::try_from(Config::load(Some(&dir.join("demo.toml")), &[]).unwrap()).unwrap();
    let mut keys = Vec::new();
    leaf_keys(&own, "", &mut keys);
    for (key, v) in keys.iter().filter(|(k, _)| k != EXTENDS) {
        assert_ne!(value_at(&demo, key), Some(v), "full.toml repeats demo.toml's `{key}`");
    }
    let full = Config::load(Some(&dir.join("full.toml")), &[]).unwrap();
    assert_ne!(full, Config::load(Some(&dir.join("demo.toml")), &[]).unwrap());
}

fn leaves(schema: &docs::Schema, s: &docs::Struct) -> usize {
    s.fields.iter().map(|f| schema.section(&f.ty).map_or(1, |(_, ss)| leaves(schema, ss))).sum()
}

/// Every key `config show` prints has its doc comment, and the output loads back to the config.
#[test]
fn show_documents_every_key_and_round_trips() {
    let schema = docs::Schema::read();
    fn walk(schema: &docs::Schema, s: &docs::Struct, path: &str, n: &mut usize) {
        for f in &s.fields {
            let key = if path.is_empty() { f.key.clone() } else { format!("{path}.{}", f.key) };
            match schema.section(&f.ty) {
                Some((_, ss)) => {
                    assert!(!(f.doc.is_empty() && ss.doc.is_empty()), "section `{key}` has no doc comment");
                    walk(schema, ss, &key, n);
                }
                None => {
                    assert!(!f.doc.trim().is_empty(), "config key `{key}` has no doc comment");
                    *n += 1;
                }
            }
        }
    }
    let mut n = 0;
    walk(&schema, schema.root(), "", &mut n);
    assert!(n > 150, "only {n} keys read from the config structs");
    for p in shipped_configs().into_iter().map(Some).chain([None]) {
        let cfg = Config::load(p.as_deref(), &[]).unwrap();
        let text = docs::show(&cfg, "header");
        assert_eq!(Config::from_toml_str(&text, "show").unwrap(), cfg, "{p:?}");
        let lines: Vec<&str> = text.lines().collect();
        let mut printed = 0;
        for (i, l) in lines.iter().enumerate() {
            if !l.starts_with('#') && !l.is_empty() {
                assert!(i > 0 && lines[i - 1].starts_with("# "), "{p:?}: `{l}` printed without its comment");
                printed += usize::from(!l.starts_with('['));
            }
        }
        // Every key with a value is printed (only unset optional keys are comments).
        let unset: usize = lines
            .iter()
            .filter_map(|l| l.strip_prefix("# ")?.strip_suffix(" is unset"))
            .map(|k| match k.strip_prefix('[').and_then(|k| k.strip_suffix(']')) {
                Some(section) => {
                    leaves(&schema, schema.section(&schema.field(section).unwrap().ty).unwrap().1)
                }
                None => 1,
            })
            .sum();
        assert_eq!(printed + unset, n, "{p:?}");
    }
}

/// Every key of every shipped config is a key of the schema (so `config show` documents it).
#[test]
fn shipped_config_keys_are_known() {
    let schema = docs::Schema::read();
    for p in shipped_configs() {
        let own: toml::Table = toml::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        let mut keys = Vec::new();
        leaf_keys(&own, "", &mut keys);
        for (key, _) in keys.iter().filter(|(k, _)| k != EXTENDS) {
            assert!(schema.field(key).is_some(), "{}: `{key}` is not a config key", p.display());
        }
    }
}

/// Every key line of a shipped config carries a comment (its meaning and unit) on the line.
#[test]
fn shipped_config_keys_have_comments() {
    for p in shipped_configs() {
        let text = std::fs::read_to_string(&p).unwrap();
        for (i, l) in text.lines().enumerate() {
            let code = l.split('#').next().unwrap();
            if code.contains('=') && !l.trim_start().starts_with('#') {
                let comment = l[code.len()..].trim_start_matches('#').trim();
                assert!(comment.len() > 3, "{}:{}: `{l}` has no comment", p.display(), i + 1);
            }
        }
    }
}
