//! A record of bundle files whose SHA-256 was verified, so that opening the same unchanged
//! bundle again does not hash its weights again (a 60 MB bundle took ~0.15 s to hash, a 2.9 GB
//! one ~6 s).
//!
//! An entry holds a file's canonical path, size, modification and status-change times and inode
//! as they were when its hash matched `model.json`. A file is trusted without hashing only when
//! all of them are unchanged and the hash `model.json` asks for is the recorded one. Writing a
//! file changes its status-change time, which no tool sets back, so an edited, replaced or
//! truncated file is hashed again. As git does for its index, a file whose times are less than
//! [`RACY_SECS`] older than the verification is not recorded: a write in the same clock tick
//! as the verification could otherwise go unseen.
//!
//! The record lives in `$POINTST3R_VERIFY_CACHE` (a file; `off` disables it), else
//! `$XDG_CACHE_HOME/pointst3r/verified.json`, else `~/.cache/pointst3r/verified.json`. A
//! missing, unreadable or corrupt record only costs the hashing; it is written atomically.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

/// Files younger than this (seconds, against the verification time) are not recorded.
pub const RACY_SECS: u64 = 2;

/// Entries kept at most (the oldest verifications are dropped first).
const MAX_ENTRIES: usize = 512;

static HASHED: AtomicUsize = AtomicUsize::new(0);

/// Files whose SHA-256 this process computed to open a bundle (for tests and benchmarks).
pub fn files_hashed() -> usize {
    HASHED.load(Ordering::Relaxed)
}

pub(crate) fn count_hash() {
    HASHED.fetch_add(1, Ordering::Relaxed);
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
struct Entry {
    bytes: u64,
    modified_ns: u128,
    changed_ns: u128,
    inode: u64,
    sha256: String,
    verified_s: u64,
}

/// The record (see the module docs).
#[derive(Debug, Default)]
pub struct Record {
    path: Option<PathBuf>,
    entries: BTreeMap<String, Entry>,
}

fn record_path() -> Option<PathBuf> {
    super::user_cache_file("POINTST3R_VERIFY_CACHE", "verified.json")
}

fn nanos(t: std::io::Result<SystemTime>) -> Option<u128> {
    t.ok()?
        .duration_since(UNIX_EPOCH)
        .ok()
        .map(|d| d.as_nanos())
}

/// (modified, status-changed, inode) of a file; `None` where the platform does not say.
fn stamps(meta: &std::fs::Metadata) -> Option<(u128, u128, u64)> {
    let modified = nanos(meta.modified())?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        let changed = meta.ctime() as i128 * 1_000_000_000 + meta.ctime_nsec() as i128;
        Some((modified, u128::try_from(changed).ok()?, meta.ino()))
    }
    #[cfg(not(unix))]
    {
        Some((modified, modified, 0))
    }
}

fn now_s() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

impl Record {
    /// Reads the record (empty when there is none or it is disabled).
    pub fn load() -> Self {
        let path = record_path();
        let entries = path
            .as_ref()
            .and_then(|p| std::fs::read_to_string(p).ok())
            .and_then(|s| serde_json::from_str(&s).ok())
            .unwrap_or_default();
        Record { path, entries }
    }

    /// Whether `file` (canonical) with `meta` was verified against `sha256` and is unchanged.
    pub fn is_verified(&self, file: &Path, meta: &std::fs::Metadata, sha256: &str) -> bool {
        let (Some(e), Some((m, c, ino))) = (
            self.entries.get(&file.to_string_lossy().into_owned()),
            stamps(meta),
        ) else {
            return false;
        };
        e.bytes == meta.len()
            && e.modified_ns == m
            && e.changed_ns == c
            && e.inode == ino
            && e.sha256.eq_ignore_ascii_case(sha256)
    }

    /// Records that `file` (canonical) with `meta` hashed to `sha256`, unless it is too
    /// recent; returns whether it was recorded.
    pub fn insert(&mut self, file: &Path, meta: &std::fs::Metadata, sha256: &str) -> bool {
        let Some((m, c, ino)) = stamps(meta) else {
            return false;
        };
        let now = now_s();
        let newest_s = (m.max(c) / 1_000_000_000) as u64;
        if newest_s + RACY_SECS > now {
            return false;
        }
        self.entries.insert(
            file.to_string_lossy().into_owned(),
            Entry {
                bytes: meta.len(),
                modified_ns: m,
                changed_ns: c,
                inode: ino,
                sha256: sha256.to_ascii_lowercase(),
                verified_s: now,
            },
        );
        while self.entries.len() > MAX_ENTRIES {
            let oldest = self
                .entries
                .iter()
                .min_by_key(|(_, e)| e.verified_s)
                .map(|(k, _)| k.clone());
            match oldest {
                Some(k) => self.entries.remove(&k),
                None => break,
            };
        }
        true
    }

    /// Writes the record atomically; a record that cannot be written costs only the next
    /// open's hashing.
    pub fn save(&self) {
        let Some(path) = &self.path else { return };
        if let Some(dir) = path.parent() {
            if std::fs::create_dir_all(dir).is_err() {
                return;
            }
        }
        if let Ok(text) = serde_json::to_string_pretty(&self.entries) {
            let mut tmp = path.as_os_str().to_owned();
            tmp.push(format!(".{}.partial", std::process::id()));
            let tmp = PathBuf::from(tmp);
            if std::fs::write(&tmp, text).is_ok() && std::fs::rename(&tmp, path).is_err() {
                let _ = std::fs::remove_file(&tmp);
            }
        }
    }
}
