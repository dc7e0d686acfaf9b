//! `pipeline.toml`: every stage's parameters with their defaults in one place. Unknown keys are errors that
//! name the key.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    pub select: crate::select::SelectConfig,
    pub depth: crate::mvs::DepthConfig,
    pub fusion: crate::fusion::FusionConfig,
}

impl PipelineConfig {
    /// Parses a config text; `origin` names it in errors.
    pub fn parse(text: &str, origin: &Path) -> Result<Self> {
        let cfg: PipelineConfig = toml::from_str(text).map_err(|e| {
            Error::format(
                origin,
                format!("invalid pipeline config: {}", e.to_string().trim()),
            )
        })?;
        cfg.validate().map_err(|m| Error::format(origin, m))?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::parse(&text, path)
    }

    /// Loads `path` if given, else the defaults.
    pub fn load_or_default(path: Option<&Path>) -> Result<Self> {
        match path {
            Some(p) => Self::load(p),
            None => Ok(Self::default()),
        }
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        self.select.validate()?;
        self.depth.validate()?;
        self.fusion.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_pipeline_toml_equals_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipeline.toml");
        assert_eq!(
            PipelineConfig::load(&path).unwrap(),
            PipelineConfig::default()
        );
    }

    #[test]
    fn unknown_keys_are_named() {
        let e = PipelineConfig::parse("[select]\nnum_sourcez = 3\n", Path::new("my.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("my.toml") && e.contains("num_sourcez"), "{e}");
    }
}
