//! `endfuser config`: a preset's model config as YAML (the weights sidecar format).
use anyhow::{Context, Result};
use endfuser::model::Config;

pub fn run(preset: &str) -> Result<()> {
    let cfg = Config::preset(preset).with_context(|| format!("unknown preset `{preset}` (have {:?})", Config::PRESETS))?;
    print!("{}", serde_yaml::to_string(&cfg)?);
    Ok(())
}
