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
