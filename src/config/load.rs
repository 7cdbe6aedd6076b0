//! Loading each configuration file: TOML → typed → validated. The daemon's own tables live in
//! [`super::daemon`]; the simulator's and the mocap's live beside what they configure
//! ([`crate::sim::config`], [`crate::mocap`]) and are loaded here, so that neither of those
//! modules depends on this one (no import circle).

use super::{parse_toml, ConfigError};
use crate::mocap::MocapConfig;
use crate::sim::config::SimConfig;
use std::path::Path;

impl MocapConfig {
    /// Parses and validates a TOML document holding `[source]` and `[world]` tables.
    pub fn from_toml_str(src: &str) -> Result<MocapConfig, ConfigError> {
        let cfg: MocapConfig = parse_toml(src)?;
        cfg.validate()?;
        Ok(cfg)
    }
}

impl SimConfig {
    /// Parses and validates a TOML document.
    pub fn from_toml_str(src: &str) -> Result<SimConfig, ConfigError> {
        let cfg: SimConfig = parse_toml(src)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads, parses and validates a TOML file.
    pub fn load(path: &Path) -> Result<SimConfig, ConfigError> {
        let src = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        SimConfig::from_toml_str(&src)
    }
}
