//! The configuration is documented in one place, `docs/configuration.md`, and listed with its
//! defaults and ranges in `deploy/valhil.toml`; this test fails, naming each key, when either
//! and the loader disagree.
//!
//! - **The loader's keys** come from the code: the default [`Config`] serialised to TOML (what
//!   the loader merges a file over) and flattened to dotted keys (an array is one key), plus
//!   the optional keys the defaults leave out (`None` is not serialised), taken from the
//!   range table [`valhil_core::config::bounds::RANGES`] and expanded over the concrete tables
//!   its patterns stand for (`run.realtime.node.x` over the four nodes). Each of those is
//!   shown to be a key the loader accepts by loading a file that sets it.
//! - **The documented keys** are read from `docs/configuration.md`: a heading naming a table
//!   in backticks (`` `[run.esc]` ``, `` `[run.realtime.{plant,sensors}]` `` for several)
//!   sets the prefix of the rows below it; a row whose first cell is one backticked name is a
//!   key. When the row's second cell (the default) is one backticked TOML value, it must equal
//!   the loader's default.
//! - **`deploy/valhil.toml`'s keys** are its `key = value` lines under their `[table]`, the
//!   commented `# key = value` lines of optional keys included.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use valhil_core::config::Config;
use valhil_core::config::bounds::{RANGES, pattern_of};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn read(rel: &str) -> String {
    let path = repo().join(rel);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Every leaf of a TOML table as `dotted.key -> value` (arrays are leaves).
fn flatten(v: &toml::Value, path: &str, out: &mut BTreeMap<String, toml::Value>) {
    match v {
        toml::Value::Table(t) => {
            for (k, x) in t {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                flatten(x, &p, out);
            }
        }
        leaf => {
            out.insert(path.to_string(), leaf.clone());
        }
    }
}

fn parent(key: &str) -> &str {
    key.rsplit_once('.').map_or("", |(p, _)| p)
}

fn last(key: &str) -> &str {
    key.rsplit_once('.').map_or(key, |(_, l)| l)
}

/// The loader's defaults by key, and the optional keys (absent from the defaults).
fn loader_keys() -> (BTreeMap<String, toml::Value>, BTreeSet<String>) {
    let defaults = toml::Value::try_from(Config::default()).expect("the defaults serialise");
    let mut keys = BTreeMap::new();
    flatten(&defaults, "", &mut keys);
    // Which concrete tables each range pattern's table stands for (`control.pid` ->
    // `control.altitude`, `control.val.roll`, ...), learnt from the keys that are present.
    let mut tables: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for k in keys.keys() {
        let p = pattern_of(k);
        if p != *k {
            tables
                .entry(parent(&p).to_string())
                .or_default()
                .insert(parent(k).to_string());
        }
    }
    let mut optional = BTreeSet::new();
    for (pattern, _) in RANGES {
        let concrete: Vec<String> = match tables.get(parent(pattern)) {
            Some(ts) => ts
                .iter()
                .map(|t| format!("{t}.{}", last(pattern)))
                .collect(),
            None => vec![pattern.to_string()],
        };
        for k in concrete {
            if !keys.contains_key(&k) {
                optional.insert(k);
            }
        }
    }
    (keys, optional)
}

/// `a.{b,c}.d` -> `a.b.d`, `a.c.d` (no nesting).
fn expand(s: &str) -> Vec<String> {
    let (Some(open), Some(close)) = (s.find('{'), s.find('}')) else {
        return vec![s.to_string()];
    };
    assert!(open < close, "unbalanced braces in {s:?}");
    let (head, tail) = (&s[..open], &s[close + 1..]);
    s[open + 1..close]
        .split(',')
        .flat_map(|alt| expand(&format!("{head}{}{tail}", alt.trim())))
        .collect()
}

/// The text of a cell that is exactly one backtick span.
fn code_span(cell: &str) -> Option<&str> {
    let c = cell.trim();
    let inner = c.strip_prefix('`')?.strip_suffix('`')?;
    (!inner.contains('`')).then_some(inner)
}

/// Documented keys with the backticked default of their row, if any.
fn documented_keys(doc: &str) -> BTreeMap<String, Option<String>> {
    let mut prefixes: Vec<String> = Vec::new();
    let mut out = BTreeMap::new();
    for line in doc.lines() {
        if line.starts_with('#') {
            prefixes = match line.split('`').nth(1) {
                Some(span) if span.starts_with('[') && span.ends_with(']') => {
                    expand(&span[1..span.len() - 1])
                }
                _ => Vec::new(),
            };
            continue;
        }
        let Some(row) = line.trim().strip_prefix('|') else {
            continue;
        };
        let cells: Vec<&str> = row.split('|').collect();
        let Some(name) = cells.first().and_then(|c| code_span(c)) else {
            continue;
        };
        let default = cells.get(1).and_then(|c| code_span(c)).map(str::to_string);
        for p in &prefixes {
            for n in expand(name) {
                let key = format!("{p}.{n}");
                assert!(
                    out.insert(key.clone(), default.clone()).is_none(),
                    "docs/configuration.md documents `{key}` twice"
                );
            }
        }
    }
    out
}

/// `deploy/valhil.toml`'s keys, commented optional ones included.
fn deploy_keys(text: &str) -> BTreeSet<String> {
    let mut table = String::new();
    let mut out = BTreeSet::new();
    for line in text.lines() {
        let t = line.trim();
        if let Some(h) = t.strip_prefix('[').and_then(|h| h.strip_suffix(']')) {
            table = h.to_string();
            continue;
        }
        // Array continuation lines are indented; keys start their line.
        if line.starts_with(' ') || table.is_empty() {
            continue;
        }
        let t = t.strip_prefix("# ").unwrap_or(t);
        let Some((k, _)) = t.split_once(" = ") else {
            continue;
        };
        if k.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            out.insert(format!("{table}.{k}"));
        }
    }
    out
}

fn same_value(a: &toml::Value, b: &toml::Value) -> bool {
    use toml::Value::{Array, Float, Integer};
    match (a, b) {
        (Integer(x), Float(y)) | (Float(y), Integer(x)) => (*x as f64) == *y,
        (Float(x), Float(y)) => x == y || (x - y).abs() <= 1e-12 * x.abs().max(y.abs()),
        (Array(x), Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(p, q)| same_value(p, q))
        }
        _ => a == b,
    }
}

fn differences(what: &str, have: &BTreeSet<String>, want: &BTreeSet<String>) -> Vec<String> {
    let mut out = Vec::new();
    for k in want.difference(have) {
        out.push(format!("{what} lacks the loader's key `{k}`"));
    }
    for k in have.difference(want) {
        out.push(format!(
            "{what} names `{k}`, which the loader does not have"
        ));
    }
    out
}

#[test]
fn the_optional_keys_are_keys_the_loader_accepts() {
    let (_, optional) = loader_keys();
    assert!(
        optional.contains("run.realtime.control.sched_fifo_priority"),
        "the optional keys were not derived: {optional:?}"
    );
    for k in &optional {
        let range = valhil_core::config::bounds::range_of(k).expect("an optional key has a range");
        let text = format!("{k} = {}\n", range.lo);
        let text = if range.lo.fract() == 0.0 {
            format!("{k} = {}\n", range.lo as i64)
        } else {
            text
        };
        Config::from_toml_str(&text, "optional.toml")
            .unwrap_or_else(|e| panic!("the loader refuses `{}`: {e}", text.trim()));
    }
    // The check has teeth: a key the loader does not have is refused.
    assert!(Config::from_toml_str("run.realtime.control.no_such_key = 1\n", "x.toml").is_err());
}

#[test]
fn documented_keys_are_the_loaders_keys() {
    let (defaults, optional) = loader_keys();
    let loader: BTreeSet<String> = defaults.keys().cloned().chain(optional).collect();
    let doc = documented_keys(&read("docs/configuration.md"));
    let documented: BTreeSet<String> = doc.keys().cloned().collect();
    let deploy = deploy_keys(&read("deploy/valhil.toml"));

    let mut problems = differences("docs/configuration.md", &documented, &loader);
    problems.extend(differences("deploy/valhil.toml", &deploy, &loader));
    let mut checked = 0;
    for (key, default) in &doc {
        let (Some(text), Some(want)) = (default, defaults.get(key)) else {
            continue;
        };
        match toml::from_str::<toml::Table>(&format!("v = {text}")) {
            Ok(t) if same_value(&t["v"], want) => checked += 1,
            Ok(t) => problems.push(format!(
                "docs/configuration.md: `{key}` default `{text}` is {}, the loader's is {want}",
                t["v"]
            )),
            Err(e) => problems.push(format!(
                "docs/configuration.md: `{key}` default `{text}` is not a TOML value: {e}"
            )),
        }
    }
    assert!(
        problems.is_empty(),
        "{} difference(s):\n  {}",
        problems.len(),
        problems.join("\n  ")
    );
    // Most defaults are written out, and so checked (the rest are prose: "per table", "none").
    assert!(
        checked * 2 > doc.len(),
        "only {checked} of {} documented defaults are backticked TOML values",
        doc.len()
    );
}

#[test]
fn the_doc_parser_reads_what_it_should() {
    let doc = "# x\n## `[run.{a,b}]`\n| key | default | meaning |\n|---|---|---|\n\
               | `k` | `1` | one |\n| `m.{p,q}` | none | two |\n### Prose\n| `z` | `2` | no table |\n";
    let keys = documented_keys(doc);
    let names: Vec<&str> = keys.keys().map(String::as_str).collect();
    assert_eq!(
        names,
        [
            "run.a.k",
            "run.a.m.p",
            "run.a.m.q",
            "run.b.k",
            "run.b.m.p",
            "run.b.m.q"
        ]
    );
    assert_eq!(keys["run.a.k"].as_deref(), Some("1"));
    assert_eq!(keys["run.b.m.q"], None);
    let deploy =
        deploy_keys("# top = comment\n[run]\nx = 1\n# y = 2  # [1, 9]\nv = [\n    1,\n]\n");
    assert_eq!(
        deploy.into_iter().collect::<Vec<_>>(),
        ["run.v", "run.x", "run.y"]
    );
}
