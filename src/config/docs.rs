//! `lcdrive config show`: a resolved config as TOML with every key, defaults included, each under
//! the doc comment of its field. The doc comments on the section structs are the one source of
//! what a key means: they are read here from the sources compiled into the binary, so a key
//! documented in code is documented in the output, and one without a comment fails the tests.
use std::collections::BTreeMap;
use std::fmt::Write as _;

use super::Config;

/// The files that define the config structs (`Config`, every section, the HF backbones, `EgoBox`).
const SOURCES: &[&str] = &[
    include_str!("mod.rs"),
    include_str!("backbone.rs"),
    include_str!("closed_loop.rs"),
    include_str!("codebook.rs"),
    include_str!("data.rs"),
    include_str!("eval.rs"),
    include_str!("grpo.rs"),
    include_str!("lwm.rs"),
    include_str!("model.rs"),
    include_str!("privileged.rs"),
    include_str!("reproduce.rs"),
    include_str!("text.rs"),
    include_str!("train.rs"),
    include_str!("vit.rs"),
    include_str!("vla.rs"),
    include_str!("../geometry.rs"),
];

/// One field of a config struct: its key, its type as written, its doc comment.
#[derive(Debug, Clone)]
pub struct Field {
    pub key: String,
    pub ty: String,
    pub doc: String,
}

/// A config struct: its doc comment and its fields in source order.
#[derive(Debug, Clone, Default)]
pub struct Struct {
    pub doc: String,
    pub fields: Vec<Field>,
}

/// Every `pub struct` of [`SOURCES`] by name.
#[derive(Debug)]
pub struct Schema(BTreeMap<String, Struct>);

impl Schema {
    /// Read the structs from the compiled-in sources: `///` lines, then optional attributes,
    /// then `pub struct Name {` or a `pub key: Type,` field line inside one.
    pub fn read() -> Self {
        let mut structs = BTreeMap::new();
        for src in SOURCES {
            let (mut doc, mut cur): (Vec<&str>, Option<(String, Struct)>) = (Vec::new(), None);
            for line in src.lines() {
                let t = line.trim();
                if let Some(d) = t.strip_prefix("///") {
                    doc.push(d.strip_prefix(' ').unwrap_or(d));
                    continue;
                }
                if t.starts_with("#[") {
                    continue;
                }
                if let Some(name) = t.strip_prefix("pub struct ").and_then(|r| r.strip_suffix(" {")) {
                    cur = Some((name.to_string(), Struct { doc: doc.join("\n"), fields: Vec::new() }));
                } else if line.starts_with('}') {
                    if let Some((name, s)) = cur.take() {
                        structs.insert(name, s);
                    }
                } else if let (Some((_, s)), Some(f)) = (cur.as_mut(), t.strip_prefix("pub ")) {
                    if let Some((key, ty)) = f.strip_suffix(',').and_then(|f| f.split_once(": ")) {
                        s.fields.push(Field { key: key.into(), ty: ty.into(), doc: doc.join("\n") });
                    }
                }
                doc.clear();
            }
        }
        Schema(structs)
    }

    /// The struct a field's type names, if it is a config struct (`Option<T>` names `T`).
    pub fn section(&self, ty: &str) -> Option<(&str, &Struct)> {
        let ty = ty.strip_prefix("Option<").and_then(|t| t.strip_suffix('>')).unwrap_or(ty);
        self.0.get_key_value(ty).map(|(k, s)| (k.as_str(), s))
    }

    pub fn root(&self) -> &Struct {
        &self.0["Config"]
    }

    /// The field a dotted key names (`train.stage0.lr`), from `Config` down.
    pub fn field(&self, key: &str) -> Option<&Field> {
        let mut s = self.root();
        let mut parts = key.split('.').peekable();
        while let Some(p) = parts.next() {
            let f = s.fields.iter().find(|f| f.key == p)?;
            if parts.peek().is_none() {
                return Some(f);
            }
            s = self.section(&f.ty)?.1;
        }
        None
    }
}

/// `cfg` with every section and key the stored form leaves out when default (`[privileged]`,
/// `[vit]`, `model.dtype`) put back.
fn full_value(cfg: &Config) -> toml::Table {
    fn v<T: serde::Serialize>(x: &T) -> toml::Value {
        toml::Value::try_from(x).expect("config sections serialise")
    }
    let mut t = match toml::Value::try_from(cfg).expect("the config serialises") {
        toml::Value::Table(t) => t,
        _ => unreachable!("a struct serialises as a table"),
    };
    t.insert("privileged".into(), v(&cfg.privileged));
    t.insert("vit".into(), v(&cfg.vit));
    if let Some(toml::Value::Table(m)) = t.get_mut("model") {
        m.insert("dtype".into(), v(&cfg.model.dtype));
    }
    t
}

fn comment(out: &mut String, doc: &str) {
    for l in doc.lines() {
        let _ = writeln!(out, "{}", format!("# {l}").trim_end());
    }
}

/// `cfg` as TOML: a `[section]` per struct under its doc comment, each key under its field's doc
/// comment; an unset optional key is shown as a comment. `header` (comment lines) goes first.
/// Loading the output gives `cfg` back.
pub fn show(cfg: &Config, header: &str) -> String {
    let schema = Schema::read();
    let mut out = String::new();
    comment(&mut out, header);
    write_table(&mut out, &schema, schema.root(), &full_value(cfg), "");
    out
}

fn write_table(out: &mut String, schema: &Schema, s: &Struct, table: &toml::Table, path: &str) {
    let sub = |f: &Field| schema.section(&f.ty);
    for f in s.fields.iter().filter(|f| sub(f).is_none()) {
        out.push('\n');
        comment(out, &f.doc);
        match table.get(&f.key) {
            Some(v) => {
                let _ = writeln!(out, "{} = {v}", f.key);
            }
            None => {
                let _ = writeln!(out, "# {} is unset", f.key);
            }
        }
    }
    for f in s.fields.iter() {
        let Some((_, ss)) = sub(f) else { continue };
        let key = if path.is_empty() { f.key.clone() } else { format!("{path}.{}", f.key) };
        out.push('\n');
        comment(out, if ss.doc.is_empty() { &f.doc } else { &ss.doc });
        match table.get(&f.key).and_then(toml::Value::as_table) {
            Some(t) => {
                let _ = writeln!(out, "[{key}]");
                write_table(out, schema, ss, t, &key);
            }
            None => {
                let _ = writeln!(out, "# [{key}] is unset");
            }
        }
    }
}
