//! Bounding the VLM response cache: `wksp cache-prune DIR --max-mb N` removes the entries used
//! least recently until the cache holds at most N MB. A cache hit refreshes its entry's
//! modification time ([`touch`]), so "least recently used" is the oldest modification time.
//!
//! # Layout read
//! `DIR/<2 hex>/<64 hex>.json`, one reply per file, as [`super::client`] writes them; anything
//! else in `DIR` is left alone.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use crate::core::error::{Error, Result};

/// What a prune did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PruneReport {
    /// Entries kept.
    pub kept: usize,
    /// Bytes they hold.
    pub kept_bytes: u64,
    /// Entries removed.
    pub removed: usize,
    /// Bytes freed.
    pub removed_bytes: u64,
}

/// Marks the entry at `path` as just used (best effort: a read-only cache still serves).
pub fn touch(path: &Path) {
    if let Ok(file) = std::fs::File::options().append(true).open(path) {
        let _ = file.set_modified(SystemTime::now());
    }
}

/// Removes the least recently used entries of the cache `dir` until its entries hold at most
/// `max_bytes`.
pub fn prune(dir: &Path, max_bytes: u64) -> Result<PruneReport> {
    let mut entries: Vec<(SystemTime, u64, PathBuf)> = Vec::new();
    let shards = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    for shard in shards {
        let shard = shard.map_err(|e| Error::io(dir, e))?.path();
        let is_shard = shard.is_dir() && shard.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.len() == 2 && n.chars().all(|c| c.is_ascii_hexdigit()));
        if !is_shard {
            continue;
        }
        for entry in std::fs::read_dir(&shard).map_err(|e| Error::io(&shard, e))? {
            let path = entry.map_err(|e| Error::io(&shard, e))?.path();
            if path.extension().is_none_or(|x| x != "json") {
                continue;
            }
            let meta = match std::fs::metadata(&path) {
                Ok(meta) => meta,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
                Err(e) => return Err(Error::io(&path, e)),
            };
            entries.push((meta.modified().unwrap_or(SystemTime::UNIX_EPOCH), meta.len(), path));
        }
    }
    // Newest first; ties by path, so a prune is the same on every run.
    entries.sort_by(|a, b| b.0.cmp(&a.0).then_with(|| a.2.cmp(&b.2)));
    let mut report = PruneReport { kept: 0, kept_bytes: 0, removed: 0, removed_bytes: 0 };
    // The newest entries that fit are kept; from the first that does not, every older one goes.
    let mut full = false;
    for (_, size, path) in entries {
        full = full || report.kept_bytes + size > max_bytes;
        if !full {
            report.kept += 1;
            report.kept_bytes += size;
            continue;
        }
        match std::fs::remove_file(&path) {
            Ok(()) => {
                report.removed += 1;
                report.removed_bytes += size;
            }
            // Removed meanwhile (another prune): nothing to do.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(Error::io(&path, e)),
        }
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(dir: &Path, key: char, bytes: usize, age_s: u64) -> PathBuf {
        let name: String = std::iter::repeat_n(key, 64).collect();
        let path = dir.join(&name[..2]).join(format!("{name}.json"));
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, vec![b'x'; bytes]).unwrap();
        let file = std::fs::File::options().append(true).open(&path).unwrap();
        file.set_modified(SystemTime::now() - std::time::Duration::from_secs(age_s)).unwrap();
        path
    }

    #[test]
    fn the_least_recently_used_entries_go_first_and_a_hit_counts_as_use() {
        let dir = tempfile::tempdir().unwrap();
        let old = entry(dir.path(), 'a', 100, 300);
        let middle = entry(dir.path(), 'b', 100, 200);
        let new = entry(dir.path(), 'c', 100, 100);
        let small_and_oldest = entry(dir.path(), 'd', 10, 400);
        std::fs::write(dir.path().join("notes.txt"), "not an entry").unwrap();
        touch(&old); // a hit: now the newest
        // The oldest entry would fit in the room left, but it is older than one that did not.
        let report = prune(dir.path(), 250).unwrap();
        assert_eq!(report, PruneReport { kept: 2, kept_bytes: 200, removed: 2, removed_bytes: 110 });
        assert!(old.exists() && new.exists() && !middle.exists() && !small_and_oldest.exists());
        assert!(dir.path().join("notes.txt").exists());
        assert_eq!(prune(dir.path(), 0).unwrap().removed, 2);
        assert!(prune(&dir.path().join("none"), 0).unwrap_err().to_string().contains("none"));
    }
}
