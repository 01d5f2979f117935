//! `docs/configuration.md` against the parsers, so the reference cannot go stale.
//!
//! Experiment file: the keys the parser accepts are traced from `ExperimentConfig`'s
//! `Deserialize` impl itself (a deserializer that records every struct field it is asked
//! for, optional ones included), and the defaults are read from the effective experiment a
//! sweep writes (`flexvln::run::sweep::effective_experiment_toml`). Every accepted key
//! must have one row with the right default; every row must be an accepted key.
//!
//! Sweep file: its structs are private, so the keys are read from the parser's own refusal
//! of an unknown key in each section ("unknown field `…`, expected one of …"); rows and
//! accepted keys must be the same set. Its defaults are prose (the file's stem, the largest
//! `run.concurrency`) and are not checked.
//!
//! The doc's table rows look like ``| `dotted.key` | `toml literal` | meaning |``, or with
//! `required` / `optional` (no default: unset unless given) in the default column. Map-like
//! tables use a placeholder: `llm.models.<key>.*`, `llm.roles.<role>`; arrays of tables use
//! `[]`: `runs[].config`.

use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use serde::de::value::Error as DeError;
use serde::de::{self, DeserializeSeed, IntoDeserializer, Visitor};
use serde::Deserialize;

use flexvln::run::ExperimentConfig;

const DOC: &str = "docs/configuration.md";
/// The one experiment key without a default, set by the probe below.
const PROBE: &str = "[llm.models.\"<key>\"]\nmodel = \"probe\"\n";

/// What the default column of a row says.
#[derive(Debug, Clone, PartialEq)]
enum DocDefault {
    Literal(toml::Value),
    Required,
    Optional,
    /// Sweep rows: prose.
    Text(String),
}

/// The rows of the doc's tables under the `## <section>` heading: dotted key → default.
fn doc_rows(section: &str) -> BTreeMap<String, DocDefault> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(DOC);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut rows = BTreeMap::new();
    let mut inside = false;
    for (n, line) in text.lines().enumerate() {
        if let Some(h) = line.strip_prefix("## ") {
            inside = h.trim() == section;
            continue;
        }
        if !inside || !line.starts_with("| `") {
            continue;
        }
        let cells: Vec<&str> = line.trim_matches('|').splitn(3, " | ").map(str::trim).collect();
        assert_eq!(cells.len(), 3, "{DOC}:{}: a row is | key | default | meaning |", n + 1);
        let key = cells[0].trim_matches('`').to_string();
        let default = match cells[1] {
            "required" => DocDefault::Required,
            "optional" => DocDefault::Optional,
            lit if lit.starts_with('`') && lit.ends_with('`') && section == "Experiment file" => {
                let lit = lit.trim_matches('`');
                let doc: toml::Table = toml::from_str(&format!("v = {lit}"))
                    .unwrap_or_else(|e| panic!("{DOC}:{}: `{key}`: default `{lit}` is not a TOML value: {e}", n + 1));
                DocDefault::Literal(doc["v"].clone())
            }
            other if section == "Experiment file" => panic!(
                "{DOC}:{}: `{key}`: the default is a TOML literal in backticks, `required` or `optional`, found {other}",
                n + 1
            ),
            other => DocDefault::Text(other.to_string()),
        };
        assert!(
            rows.insert(key.clone(), default).is_none(),
            "{DOC}:{}: `{key}` has two rows",
            n + 1
        );
    }
    assert!(!rows.is_empty(), "{DOC}: no rows under `## {section}`");
    rows
}

/// Flatten a table to dotted leaf keys.
fn flatten(prefix: &str, t: &toml::Table, out: &mut BTreeMap<String, toml::Value>) {
    for (k, v) in t {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(inner) => flatten(&key, inner, out),
            _ => {
                out.insert(key, v.clone());
            }
        }
    }
}

// ---- The tracer: every key `ExperimentConfig` accepts, from its Deserialize impl. ----

/// Deserializes any config type into a value it makes up, recording the dotted path of
/// every leaf it is asked for (struct fields are walked whether they have defaults or not;
/// an `Option` is walked as `Some`; a map gets one entry named by [`placeholder`]).
struct Tracer<'a> {
    path: String,
    keys: &'a RefCell<BTreeSet<String>>,
}

fn placeholder(map_path: &str) -> &'static str {
    match map_path {
        "llm.roles" => "<role>",
        _ => "<key>",
    }
}

impl<'a> Tracer<'a> {
    fn leaf(&self) {
        self.keys.borrow_mut().insert(self.path.clone());
    }
    fn child(&self, name: &str) -> Tracer<'a> {
        let path = if self.path.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.path)
        };
        Tracer { path, keys: self.keys }
    }
}

macro_rules! leaf {
    ($($method:ident => $visit:ident($($value:expr)?)),* $(,)?) => {
        $(fn $method<V: Visitor<'de>>(self, v: V) -> Result<V::Value, DeError> {
            self.leaf();
            v.$visit($($value)?)
        })*
    };
}

impl<'de, 'a> de::Deserializer<'de> for Tracer<'a> {
    type Error = DeError;

    fn deserialize_any<V: Visitor<'de>>(self, _v: V) -> Result<V::Value, DeError> {
        Err(de::Error::custom(format!(
            "`{}`: a type the tracer cannot make up a value for (extend tests/config_doc.rs)",
            self.path
        )))
    }

    leaf! {
        deserialize_bool => visit_bool(false),
        deserialize_i8 => visit_i64(1), deserialize_i16 => visit_i64(1),
        deserialize_i32 => visit_i64(1), deserialize_i64 => visit_i64(1),
        deserialize_u8 => visit_u64(1), deserialize_u16 => visit_u64(1),
        deserialize_u32 => visit_u64(1), deserialize_u64 => visit_u64(1),
        deserialize_f32 => visit_f64(1.0), deserialize_f64 => visit_f64(1.0),
        deserialize_char => visit_char('x'),
        deserialize_str => visit_str("x"), deserialize_string => visit_str("x"),
        deserialize_bytes => visit_bytes(b"x"), deserialize_byte_buf => visit_bytes(b"x"),
        deserialize_unit => visit_unit(),
        deserialize_identifier => visit_str("x"),
        deserialize_ignored_any => visit_unit(),
    }

    fn deserialize_option<V: Visitor<'de>>(self, v: V) -> Result<V::Value, DeError> {
        v.visit_some(self)
    }
    fn deserialize_unit_struct<V: Visitor<'de>>(self, _: &'static str, v: V) -> Result<V::Value, DeError> {
        self.leaf();
        v.visit_unit()
    }
    fn deserialize_newtype_struct<V: Visitor<'de>>(self, _: &'static str, v: V) -> Result<V::Value, DeError> {
        v.visit_newtype_struct(self)
    }
    /// A list is a leaf: its elements are never made (a `Vec<FollowerSpec>` gets `[]`).
    fn deserialize_seq<V: Visitor<'de>>(self, v: V) -> Result<V::Value, DeError> {
        self.leaf();
        v.visit_seq(de::value::SeqDeserializer::<std::iter::Empty<u8>, DeError>::new(
            std::iter::empty(),
        ))
    }
    fn deserialize_tuple<V: Visitor<'de>>(self, _: usize, v: V) -> Result<V::Value, DeError> {
        self.deserialize_seq(v)
    }
    fn deserialize_tuple_struct<V: Visitor<'de>>(self, _: &'static str, _: usize, v: V) -> Result<V::Value, DeError> {
        self.deserialize_seq(v)
    }
    fn deserialize_map<V: Visitor<'de>>(self, v: V) -> Result<V::Value, DeError> {
        let name = placeholder(&self.path);
        v.visit_map(Entries {
            names: vec![name],
            next: 0,
            parent: self,
        })
    }
    fn deserialize_struct<V: Visitor<'de>>(
        self,
        _: &'static str,
        fields: &'static [&'static str],
        v: V,
    ) -> Result<V::Value, DeError> {
        v.visit_map(Entries {
            names: fields.to_vec(),
            next: 0,
            parent: self,
        })
    }
    /// An enum is a leaf, made as its first variant.
    fn deserialize_enum<V: Visitor<'de>>(
        self,
        _: &'static str,
        variants: &'static [&'static str],
        v: V,
    ) -> Result<V::Value, DeError> {
        self.leaf();
        v.visit_enum(UnitVariant(variants[0]))
    }
}

/// The fields of a struct (or the placeholder entry of a map), each traced below its parent.
struct Entries<'a> {
    names: Vec<&'static str>,
    next: usize,
    parent: Tracer<'a>,
}

impl<'de, 'a> de::MapAccess<'de> for Entries<'a> {
    type Error = DeError;
    fn next_key_seed<K: DeserializeSeed<'de>>(&mut self, seed: K) -> Result<Option<K::Value>, DeError> {
        match self.names.get(self.next) {
            Some(name) => seed.deserialize((*name).into_deserializer()).map(Some),
            None => Ok(None),
        }
    }
    fn next_value_seed<V: DeserializeSeed<'de>>(&mut self, seed: V) -> Result<V::Value, DeError> {
        let name = self.names[self.next];
        self.next += 1;
        seed.deserialize(self.parent.child(name))
    }
}

struct UnitVariant(&'static str);

impl<'de> de::EnumAccess<'de> for UnitVariant {
    type Error = DeError;
    type Variant = Self;
    fn variant_seed<V: DeserializeSeed<'de>>(self, seed: V) -> Result<(V::Value, Self), DeError> {
        let v = seed.deserialize(self.0.into_deserializer())?;
        Ok((v, self))
    }
}

impl<'de> de::VariantAccess<'de> for UnitVariant {
    type Error = DeError;
    fn unit_variant(self) -> Result<(), DeError> {
        Ok(())
    }
    fn newtype_variant_seed<T: DeserializeSeed<'de>>(self, _: T) -> Result<T::Value, DeError> {
        Err(de::Error::custom("the tracer makes unit variants only"))
    }
    fn tuple_variant<V: Visitor<'de>>(self, _: usize, _: V) -> Result<V::Value, DeError> {
        Err(de::Error::custom("the tracer makes unit variants only"))
    }
    fn struct_variant<V: Visitor<'de>>(self, _: &'static [&'static str], _: V) -> Result<V::Value, DeError> {
        Err(de::Error::custom("the tracer makes unit variants only"))
    }
}

/// Every dotted key an experiment file may hold.
fn accepted_experiment_keys() -> BTreeSet<String> {
    let keys = RefCell::new(BTreeSet::new());
    ExperimentConfig::deserialize(Tracer {
        path: String::new(),
        keys: &keys,
    })
    .unwrap_or_else(|e| panic!("tracing ExperimentConfig: {e}"));
    keys.into_inner()
}

/// Every key's default, from the effective experiment of a file that sets only what has
/// none (the probe).
fn experiment_defaults() -> (BTreeMap<String, toml::Value>, BTreeSet<String>) {
    let probe: toml::Table = toml::from_str(PROBE).unwrap();
    let mut required = BTreeMap::new();
    flatten("", &probe, &mut required);
    let config: ExperimentConfig = toml::from_str(PROBE).expect("the probe is an experiment");
    let effective: toml::Table = toml::from_str(&flexvln::run::sweep::effective_experiment_toml(&config))
        .expect("the effective experiment is TOML");
    let mut defaults = BTreeMap::new();
    flatten("", &effective, &mut defaults);
    // The effective experiment leaves out a model's limiter when it is the local default;
    // its keys still have defaults.
    let limiter = toml::Table::try_from(flexvln::llm::config::LimiterConfig::default()).unwrap();
    flatten("llm.models.<key>.limiter", &limiter, &mut defaults);
    for k in required.keys() {
        defaults.remove(k);
    }
    (defaults, required.into_keys().collect())
}

#[test]
fn configuration_doc_lists_every_experiment_key_with_its_default() {
    let rows = doc_rows("Experiment file");
    let accepted = accepted_experiment_keys();
    let (defaults, required) = experiment_defaults();
    let mut problems = Vec::new();
    for key in &accepted {
        if !rows.contains_key(key) {
            let default = match (defaults.get(key), required.contains(key)) {
                (Some(v), _) => format!("`{v}`"),
                (None, true) => "required".into(),
                (None, false) => "optional".into(),
            };
            problems.push(format!(
                "`{key}` is accepted by the parser but has no row (default: {default})"
            ));
        }
    }
    for (key, doc) in &rows {
        if !accepted.contains(key) {
            problems.push(format!("`{key}` has a row but the parser refuses it"));
            continue;
        }
        let truth = match (defaults.get(key), required.contains(key)) {
            (Some(v), _) => DocDefault::Literal(v.clone()),
            (None, true) => DocDefault::Required,
            (None, false) => DocDefault::Optional,
        };
        if *doc != truth {
            let show = |d: &DocDefault| match d {
                DocDefault::Literal(v) => format!("`{v}`"),
                DocDefault::Required => "required".into(),
                DocDefault::Optional => "optional".into(),
                DocDefault::Text(t) => t.clone(),
            };
            problems.push(format!(
                "`{key}`: the doc says {}, the parser's default is {}",
                show(doc),
                show(&truth)
            ));
        }
    }
    assert!(
        problems.is_empty(),
        "{DOC} is out of date:\n  {}",
        problems.join("\n  ")
    );
}

/// The fields a sweep-file table accepts, from the parser's refusal of an unknown one.
fn sweep_fields(dir: &Path, table_header: &str, needed: &str) -> BTreeSet<String> {
    let file = dir.join("probe.toml");
    std::fs::write(&file, format!("{table_header}\n{needed}zzz_unknown = 1\n")).unwrap();
    let err = match flexvln::run::sweep::Sweep::load(&file) {
        Ok(_) => panic!("a sweep file with an unknown key in `{table_header}` was accepted"),
        Err(e) => e.to_string(),
    };
    let expected = err
        .split_once("unknown field `zzz_unknown`, expected")
        .unwrap_or_else(|| panic!("`{table_header}`: not an unknown-field error: {err}"))
        .1;
    expected.split('`').skip(1).step_by(2).map(str::to_string).collect()
}

#[test]
fn configuration_doc_lists_every_sweep_key() {
    let rows = doc_rows("Sweep file");
    let dir = tempfile::tempdir().unwrap();
    let mut accepted = BTreeSet::new();
    for top in sweep_fields(dir.path(), "", "") {
        // A top-level field is a leaf (`set`) or a table (`sweep.*`) or an array of tables
        // (`runs[].*`), as the doc writes it.
        let (header, prefix, needed) = if rows.keys().any(|k| k.starts_with(&format!("{top}[]."))) {
            let needed = match top.as_str() {
                "runs" => "config = \"x.toml\"\n",
                "grid" => "base = \"x.toml\"\naxes = {}\n",
                _ => "",
            };
            (format!("[[{top}]]"), format!("{top}[]."), needed)
        } else if rows.keys().any(|k| k.starts_with(&format!("{top}."))) {
            (format!("[{top}]"), format!("{top}."), "")
        } else {
            accepted.insert(top);
            continue;
        };
        for field in sweep_fields(dir.path(), &header, needed) {
            accepted.insert(format!("{prefix}{field}"));
        }
    }
    let documented: BTreeSet<String> = rows.keys().cloned().collect();
    let missing: Vec<_> = accepted.difference(&documented).collect();
    let extra: Vec<_> = documented.difference(&accepted).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "{DOC}, ## Sweep file: accepted but without a row: {missing:?}; rows the parser refuses: {extra:?}"
    );
}

/// The tracer itself: it finds optional keys the effective experiment leaves out, and the
/// placeholders of map-like tables.
#[test]
fn config_doc_tracer_finds_optional_and_map_keys() {
    let keys = accepted_experiment_keys();
    for k in [
        "llm.max_usd",
        "llm.roles.<role>",
        "llm.models.<key>.base_url",
        "llm.models.<key>.engine.threads",
        "llm.models.<key>.limiter.url_env",
        "perception.file",
        "follower.models",
        "run.subset",
    ] {
        assert!(keys.contains(k), "the tracer missed `{k}`: {keys:?}");
    }
    assert!(!keys.iter().any(|k| k.ends_with(".x")), "{keys:?}");
}
