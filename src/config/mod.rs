//! TOML → validated, typed configuration. Every table denies unknown keys, and every error names
//! the offending key (`controller.lambda1: must be > 0, got -1`), so a typo in a lab's config file
//! is caught at load time, not in flight. Here: the shared machinery ([`ConfigError`],
//! [`parse_toml`]), the daemon's configuration ([`daemon`]: `fieldpilot run`'s file), and the
//! loading of every configuration file (`load`). The simulator's and the mocap's table types live
//! beside what they configure ([`crate::sim::config`], [`crate::mocap::MocapConfig`]); this module
//! loads them, and neither imports it.

pub mod daemon;
mod load;
pub mod ros2;

use crate::control::ParamError;
use std::path::PathBuf;

/// Errors loading a configuration file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Syntax errors, unknown keys and wrongly typed values. `key` is the dotted path when it
    /// could be determined from the location.
    #[error("{}{message}", key.as_ref().map(|k| format!("{k}: ")).unwrap_or_default())]
    Parse {
        key: Option<String>,
        message: String,
    },
    /// A well-formed value outside its valid range.
    #[error(transparent)]
    Invalid(#[from] ParamError),
}

impl ConfigError {
    /// The dotted key the error is about, when known.
    pub fn key(&self) -> Option<&str> {
        match self {
            ConfigError::Io { .. } => None,
            ConfigError::Parse { key, .. } => key.as_deref(),
            ConfigError::Invalid(e) => Some(&e.key),
        }
    }
}

/// Parses TOML into `T`, turning errors into [`ConfigError::Parse`] that name the key.
pub fn parse_toml<T: serde::de::DeserializeOwned>(src: &str) -> Result<T, ConfigError> {
    toml::from_str(src).map_err(|e| ConfigError::Parse {
        key: e.span().and_then(|s| key_at(src, s.start)),
        message: e.message().to_string(),
    })
}

/// The dotted key at byte offset `at` of a TOML document: the last `[table]` header above it
/// plus the key on its line. Best effort — used only to make error messages name the key.
fn key_at(src: &str, at: usize) -> Option<String> {
    let at = at.min(src.len());
    let line_start = src[..at].rfind('\n').map_or(0, |i| i + 1);
    let line_end = src[at..].find('\n').map_or(src.len(), |i| at + i);
    let line = src[line_start..line_end].trim();
    let key = line
        .split_once('=')
        .map(|(k, _)| k.trim().trim_matches('"').to_string());
    if line.starts_with('[') {
        return Some(
            line.trim_matches(|c| c == '[' || c == ']')
                .trim()
                .to_string(),
        );
    }
    let table = src[..line_start]
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('['))
        .map(|l| l.trim_matches(|c| c == '[' || c == ']').trim().to_string());
    match (table, key) {
        (Some(t), Some(k)) => Some(format!("{t}.{k}")),
        (None, Some(k)) => Some(k),
        (Some(t), None) => Some(t),
        (None, None) => None,
    }
}
