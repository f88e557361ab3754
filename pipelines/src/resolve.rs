//! One way to resolve a configuration, for every verb: the defaults or a preset (a value of the
//! config type), then a TOML file's keys laid over it table by table, then the flags that were
//! given. Flags are a struct that serializes to a TOML table with only the given flags in it
//! (`Option` fields that are `None` are left out, as are empty tables), so a flag and a file key
//! are the same key and the defaults live in one place: the config type.
//!
//! ```
//! use serde::{Deserialize, Serialize};
//! use wksp_pipelines::resolve::resolve;
//!
//! #[derive(Serialize, Deserialize, PartialEq, Debug)]
//! struct Config { episodes: usize, seed: u64 }
//! #[derive(Serialize)]
//! struct Flags { episodes: Option<usize>, seed: Option<u64> }
//!
//! let preset = Config { episodes: 100, seed: 0 };
//! let config: Config = resolve(&preset, None, &Flags { episodes: None, seed: Some(7) }).unwrap();
//! assert_eq!(config, Config { episodes: 100, seed: 7 });
//! ```

use std::path::Path;

use serde::Serialize;
use serde::de::DeserializeOwned;
use wksp_operators::{Error, Result};

/// `base` with the TOML file `file` and then `flags` laid over it.
pub fn resolve<T: Serialize + DeserializeOwned>(base: &T, file: Option<&Path>, flags: &impl Serialize) -> Result<T> {
    resolve_table(table_of(base, "the defaults")?, file, flags)
}

/// As [`resolve`], over a base table (a partial preset: the keys a task's labeling parameters
/// set, with the config type's defaults for the rest).
pub fn resolve_table<T: DeserializeOwned>(mut table: toml::Table, file: Option<&Path>, flags: &impl Serialize) -> Result<T> {
    if let Some(path) = file {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let from_file = toml::from_str::<toml::Table>(&text).map_err(|e| Error::Config(format!("{}: {}", path.display(), toml_error(&text, &e))))?;
        overlay(&mut table, from_file);
    }
    overlay(&mut table, pruned(table_of(flags, "the flags")?));
    let origin = file.map_or_else(|| "command-line flags".to_string(), |p| format!("{} and the command-line flags", p.display()));
    T::deserialize(toml::Value::Table(table)).map_err(|e| Error::Config(format!("{origin}: {}", one_line(&e.to_string()))))
}

/// `value` as a TOML table.
pub fn table_of(value: &impl Serialize, what: &str) -> Result<toml::Table> {
    toml::Table::try_from(value).map_err(|e| Error::Internal(format!("{what} as TOML: {e}")))
}

/// The keys that say which variant a table is (`[backbone] kind`, `[method] method`, ...).
const TAGS: [&str; 5] = ["kind", "task", "method", "labeler", "rule"];

/// Lays `top` over `base`: a table replaces key by key, anything else whole; a table whose
/// variant tag changes (`kind = "dinov2"` over `kind = "builtin"`) replaces the whole table,
/// since the old variant's keys mean nothing to the new one.
pub fn overlay(base: &mut toml::Table, top: toml::Table) {
    let retagged = |b: &toml::Table, t: &toml::Table| TAGS.iter().any(|k| matches!((b.get(*k), t.get(*k)), (Some(old), Some(new)) if old != new));
    for (k, v) in top {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(t)) if !retagged(b, &t) => overlay(b, t),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// `table` without its empty tables (a group of flags none of which was given).
fn pruned(table: toml::Table) -> toml::Table {
    table
        .into_iter()
        .filter_map(|(k, v)| match v {
            toml::Value::Table(t) => {
                let t = pruned(t);
                (!t.is_empty()).then_some((k, toml::Value::Table(t)))
            }
            v => Some((k, v)),
        })
        .collect()
}

/// A TOML error of `text` on one line: `line L, column C: message` (the toml crate's own
/// message draws the line over several).
pub fn toml_error(text: &str, e: &toml::de::Error) -> String {
    match e.span() {
        Some(span) => {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
            format!("line {line}, column {column}: {}", one_line(e.message()))
        }
        None => one_line(e.message()),
    }
}

/// toml puts the key path on a second line; errors here are one line.
fn one_line(text: &str) -> String {
    text.trim().split('\n').map(str::trim).filter(|l| !l.is_empty()).collect::<Vec<_>>().join(" ")
}

#[cfg(test)]
mod tests {
    use serde::Deserialize;

    use super::*;

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Station {
        image_size: usize,
        wrist: bool,
    }

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Config {
        episodes: usize,
        seed: u64,
        station: Station,
    }

    #[derive(Default, Serialize)]
    struct StationFlags {
        image_size: Option<usize>,
    }

    #[derive(Default, Serialize)]
    struct Flags {
        episodes: Option<usize>,
        station: StationFlags,
    }

    fn preset() -> Config {
        Config { episodes: 10, seed: 1, station: Station { image_size: 64, wrist: false } }
    }

    #[test]
    fn flags_override_the_file_which_overrides_the_preset_table_by_table() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("c.toml");
        std::fs::write(&file, "seed = 5\nepisodes = 20\n[station]\nwrist = true\n").unwrap();
        let flags = Flags { episodes: Some(30), station: StationFlags { image_size: Some(128) } };
        let config: Config = resolve(&preset(), Some(&file), &flags).unwrap();
        assert_eq!(config, Config { episodes: 30, seed: 5, station: Station { image_size: 128, wrist: true } });
        // No flags given: the empty station table of the flags changes nothing.
        let config: Config = resolve(&preset(), None, &Flags::default()).unwrap();
        assert_eq!(config, preset());
    }

    #[test]
    fn a_table_of_another_variant_replaces_the_whole_table() {
        let mut base: toml::Table = toml::from_str("[backbone]\nkind = \"builtin\"\ndim = 64\n[pointer]\nkind = \"oracle\"\n").unwrap();
        overlay(&mut base, toml::from_str("[backbone]\nkind = \"dinov2\"\npath = \"d\"\n[pointer]\njitter_px = 2.0\n").unwrap());
        assert_eq!(base, toml::from_str("[backbone]\nkind = \"dinov2\"\npath = \"d\"\n[pointer]\nkind = \"oracle\"\njitter_px = 2.0\n").unwrap());
    }

    #[test]
    fn a_bad_key_is_one_line_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("c.toml");
        std::fs::write(&file, "sed = 5\n").unwrap();
        let err = resolve::<Config>(&preset(), Some(&file), &Flags::default()).unwrap_err().to_string();
        assert!(err.contains("c.toml") && err.contains("sed") && !err.contains('\n'), "{err}");
    }
}
