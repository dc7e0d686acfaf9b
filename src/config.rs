//! `pipeline.toml`: every stage's parameters with their defaults in one place. Unknown keys are errors that
//! name the key; a key renamed in an earlier release is still accepted, with a warning that names its new name.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    pub select: crate::select::SelectConfig,
    pub depth: crate::mvs::DepthConfig,
    pub fusion: crate::fusion::FusionConfig,
    pub sfm: crate::sfm::SfmConfig,
    /// `--adapt`: fine-tuning the model on the scene's own images first.
    pub adapt: crate::mvs::adapt::AdaptOptions,
}

impl PipelineConfig {
    /// Parses a config text; `origin` names it in errors and warnings (renamed keys are logged).
    pub fn parse(text: &str, origin: &Path) -> Result<Self> {
        let (cfg, warnings) = Self::parse_with_warnings(text, origin)?;
        for w in &warnings {
            log::warn!("{w}");
        }
        Ok(cfg)
    }

    /// `parse`, returning the warnings about renamed keys instead of logging them.
    pub fn parse_with_warnings(text: &str, origin: &Path) -> Result<(Self, Vec<String>)> {
        let invalid = |e: toml::de::Error| {
            Error::format(
                origin,
                format!("invalid pipeline config: {}", e.to_string().trim()),
            )
        };
        let mut table: toml::Table = toml::from_str(text).map_err(invalid)?;
        let warnings = migrate_renamed_keys(&mut table, origin, RENAMED_KEYS)?;
        // Without renamed keys, the text itself is deserialised: its errors then point at a line and column.
        let cfg: PipelineConfig = if warnings.is_empty() {
            toml::from_str(text).map_err(invalid)?
        } else {
            toml::Value::Table(table).try_into().map_err(invalid)?
        };
        cfg.validate().map_err(|m| Error::format(origin, m))?;
        Ok((cfg, warnings))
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
        self.fusion.validate()?;
        self.adapt.validate()?;
        self.sfm.validate()
    }
}

/// A key of an earlier release and the key that replaced it.
struct RenamedKey {
    old: (&'static str, &'static str),
    new: (&'static str, &'static str),
    /// Whether the old value means the same under the new name (it is then moved there); otherwise it is dropped
    /// and the new key keeps its own value.
    same_meaning: bool,
    why: &'static str,
}

/// Every renamed key, kept for at least one release after the rename.
const RENAMED_KEYS: &[RenamedKey] = &[RenamedKey {
    old: ("select", "min_baseline_ratio"),
    new: ("select", "min_disparity_px"),
    same_meaning: false,
    why: "a baseline is now judged in pixels of disparity at the near end of the depth range, not as a share of \
          the mean depth",
}];

/// Rewrites renamed keys in `table` to their new names (or drops them, see `RenamedKey::same_meaning`) and says
/// what was done, one warning per key.
fn migrate_renamed_keys(
    table: &mut toml::Table,
    origin: &Path,
    renamed: &[RenamedKey],
) -> Result<Vec<String>> {
    let mut warnings = Vec::new();
    for key in renamed {
        let Some(toml::Value::Table(section)) = table.get_mut(key.old.0) else {
            continue;
        };
        let Some(value) = section.remove(key.old.1) else {
            continue;
        };
        let (old, new) = (
            format!("{}.{}", key.old.0, key.old.1),
            format!("{}.{}", key.new.0, key.new.1),
        );
        if key.same_meaning {
            let target = table
                .entry(key.new.0)
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            let toml::Value::Table(target) = target else {
                return Err(Error::format(
                    origin,
                    format!("[{}] must be a table", key.new.0),
                ));
            };
            if target.contains_key(key.new.1) {
                return Err(Error::format(
                    origin,
                    format!("{old} is the old name of {new}: give only {new}"),
                ));
            }
            target.insert(key.new.1.to_string(), value);
            warnings.push(format!(
                "{}: {old} is now called {new}; its value was taken as {new} (rename the key: the old name \
                 will go)",
                origin.display()
            ));
        } else {
            warnings.push(format!(
                "{}: {old} = {value} is replaced by {new} ({}); the old value is ignored and {new} keeps its \
                 value (see pipeline.toml)",
                origin.display(),
                key.why
            ));
        }
    }
    Ok(warnings)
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

    #[test]
    fn renamed_keys_are_accepted_with_a_warning_naming_the_new_key() {
        let text = "[select]\nmin_baseline_ratio = 0.05\nnum_sources = 4\n";
        let (cfg, warnings) =
            PipelineConfig::parse_with_warnings(text, Path::new("old.toml")).unwrap();
        assert_eq!(warnings.len(), 1, "{warnings:?}");
        assert!(
            warnings[0].contains("old.toml")
                && warnings[0].contains("select.min_baseline_ratio")
                && warnings[0].contains("select.min_disparity_px"),
            "{}",
            warnings[0]
        );
        // The rest of the file still counts, and the replaced key keeps its default.
        assert_eq!(cfg.select.num_sources, 4);
        assert_eq!(
            cfg.select.min_disparity_px,
            crate::select::SelectConfig::default().min_disparity_px
        );
        // A current file gives no warning, and a misspelt key next to a renamed one is still an error.
        let (_, none) =
            PipelineConfig::parse_with_warnings("[select]\nnum_sources = 4\n", Path::new("a.toml"))
                .unwrap();
        assert!(none.is_empty(), "{none:?}");
        let e = PipelineConfig::parse(
            "[select]\nmin_baseline_ratio = 0.05\nnum_sourcez = 4\n",
            Path::new("b.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("b.toml") && e.contains("num_sourcez"), "{e}");
    }

    #[test]
    fn a_key_renamed_with_the_same_meaning_moves_its_value() {
        let renamed = [RenamedKey {
            old: ("fusion", "min_consistent_views"),
            new: ("fusion", "min_views"),
            same_meaning: true,
            why: "",
        }];
        let mut table: toml::Table =
            toml::from_str("[fusion]\nmin_consistent_views = 5\n").unwrap();
        let w = migrate_renamed_keys(&mut table, Path::new("c.toml"), &renamed).unwrap();
        assert!(w.len() == 1 && w[0].contains("fusion.min_views"), "{w:?}");
        let cfg: PipelineConfig = toml::Value::Table(table).try_into().unwrap();
        assert_eq!(cfg.fusion.min_views, 5);
        // Both names at once is ambiguous: an error naming both.
        let mut both: toml::Table =
            toml::from_str("[fusion]\nmin_consistent_views = 5\nmin_views = 2\n").unwrap();
        let e = migrate_renamed_keys(&mut both, Path::new("d.toml"), &renamed)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("min_consistent_views") && e.contains("fusion.min_views"),
            "{e}"
        );
    }
}
