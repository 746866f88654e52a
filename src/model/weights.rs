//! Strict safetensors loading: one error lists every missing, unexpected, mis-shaped and non-finite tensor by name.
use std::fmt;
use std::path::{Path, PathBuf};
use tch::{nn::VarStore, Kind, Tensor};

#[derive(Debug, Default, Clone, PartialEq)]
pub struct MismatchReport {
    pub missing: Vec<String>,
    pub unexpected: Vec<String>,
    /// (name, expected shape, shape in file)
    pub shape_mismatch: Vec<(String, Vec<i64>, Vec<i64>)>,
    /// (name, expected dtype, dtype in file)
    pub dtype_mismatch: Vec<(String, Kind, Kind)>,
    /// Float tensors holding NaN or Inf.
    pub non_finite: Vec<String>,
}

impl MismatchReport {
    pub fn is_empty(&self) -> bool {
        self.missing.is_empty()
            && self.unexpected.is_empty()
            && self.shape_mismatch.is_empty()
            && self.dtype_mismatch.is_empty()
            && self.non_finite.is_empty()
    }
}

impl fmt::Display for MismatchReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let list = |f: &mut fmt::Formatter<'_>, what: &str, names: &[String]| -> fmt::Result {
            if !names.is_empty() {
                writeln!(f, "  {} {what}:", names.len())?;
                for n in names {
                    writeln!(f, "    {n}")?;
                }
            }
            Ok(())
        };
        list(f, "missing tensors", &self.missing)?;
        list(f, "unexpected tensors", &self.unexpected)?;
        if !self.shape_mismatch.is_empty() {
            writeln!(f, "  {} shape mismatches:", self.shape_mismatch.len())?;
            for (n, want, got) in &self.shape_mismatch {
                writeln!(f, "    {n}: model {want:?}, file {got:?}")?;
            }
        }
        if !self.dtype_mismatch.is_empty() {
            writeln!(f, "  {} dtype mismatches:", self.dtype_mismatch.len())?;
            for (n, want, got) in &self.dtype_mismatch {
                writeln!(f, "    {n}: model {want:?}, file {got:?}")?;
            }
        }
        list(f, "tensors with NaN/Inf", &self.non_finite)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    #[error("cannot read weights file {path}: {source}")]
    Read { path: PathBuf, source: tch::TchError },
    #[error("cannot write weights file {path}: {source}")]
    Write { path: PathBuf, source: tch::TchError },
    #[error("weights file {path} does not match the model{scope}:\n{report}")]
    Mismatch { path: PathBuf, scope: String, report: MismatchReport },
    #[error("config {path}: {msg}")]
    Config { path: PathBuf, msg: String },
    #[error("weights file {path} not found")]
    NotFound { path: PathBuf },
    #[error("device `{device}`: {msg}")]
    Device { device: String, msg: String },
}

/// Compare the file's tensors with the store's variables under `prefix` (file key k ↔ variable `prefix` + k).
pub fn check(vs: &VarStore, file: &[(String, Tensor)], prefix: &str) -> MismatchReport {
    let vars = vs.variables();
    let mut report = MismatchReport::default();
    let mut seen = std::collections::HashSet::new();
    for (name, t) in file {
        let full = format!("{prefix}{name}");
        match vars.get(&full) {
            None => report.unexpected.push(name.clone()),
            Some(v) => {
                seen.insert(full);
                if v.size() != t.size() {
                    report.shape_mismatch.push((name.clone(), v.size(), t.size()));
                } else if v.kind() != t.kind() {
                    report.dtype_mismatch.push((name.clone(), v.kind(), t.kind()));
                } else if t.is_floating_point() && !bool::try_from(t.isfinite().all()).unwrap_or(false) {
                    report.non_finite.push(name.clone());
                }
            }
        }
    }
    report.missing = vars.keys().filter(|k| k.starts_with(prefix) && !seen.contains(*k)).map(|k| k[prefix.len()..].to_string()).collect();
    report.missing.sort();
    report.unexpected.sort();
    report
}

/// Load `path` into the variables under `prefix`, all or nothing.
pub fn load_strict(vs: &VarStore, path: &Path, prefix: &str) -> Result<(), WeightsError> {
    let file = Tensor::read_safetensors(path).map_err(|source| WeightsError::Read { path: path.into(), source })?;
    let report = check(vs, &file, prefix);
    if !report.is_empty() {
        let scope = if prefix.is_empty() { String::new() } else { format!(" (loading into `{prefix}*`)") };
        return Err(WeightsError::Mismatch { path: path.into(), scope, report });
    }
    let vars = vs.variables();
    tch::no_grad(|| {
        for (name, t) in &file {
            let mut v = vars[&format!("{prefix}{name}")].shallow_clone();
            v.copy_(&t.to_device(v.device()));
        }
    });
    Ok(())
}

/// Save every variable (optionally only those under `prefix`, with the prefix stripped).
pub fn save(vs: &VarStore, path: &Path, prefix: &str) -> Result<(), WeightsError> {
    let mut named: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .filter(|(k, _)| k.starts_with(prefix))
        .map(|(k, v)| (k[prefix.len()..].to_string(), v.to_device(tch::Device::Cpu).to_kind(if v.is_floating_point() { Kind::Float } else { v.kind() })))
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    Tensor::write_safetensors(&named, path).map_err(|source| WeightsError::Write { path: path.into(), source })
}

/// `weights/lite.safetensors` → `weights/lite.yaml`.
pub fn sidecar_path(weights: &Path) -> PathBuf {
    weights.with_extension("yaml")
}
