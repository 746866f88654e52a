//! Crash-consistent checkpoints. A checkpoint is several files (weights and their sidecar, the optimiser's moments,
//! the EMA copy, `state.json`); a kill while they are written must not leave a resume with the weights of one epoch
//! and the state of another, or with a half-written file.
//!
//! The commit: every file is written into `<out>/.checkpoint.tmp/`, `state.json` last, so that its presence there
//! means the set is whole. Then each file is renamed into `<out>/`, `state.json` last, and the folder removed. On
//! start-up [`recover`] finishes a commit whose set is whole (roll forward) and drops one that is not (roll back to
//! the previous checkpoint, still untouched in `<out>/`).
use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

pub const STATE_FILE: &str = "state.json";
const STAGING: &str = ".checkpoint.tmp";

fn staging(out: &Path) -> PathBuf {
    out.join(STAGING)
}

fn drop_staging(dir: &Path) -> Result<()> {
    std::fs::remove_dir_all(dir).with_context(|| format!("removing {}", dir.display()))
}

/// Write one checkpoint: `write(dir)` puts every file but `state.json` into `dir`; `state` is then written and the
/// whole set moved into `out`.
pub fn commit(out: &Path, state: &impl serde::Serialize, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let dir = staging(out);
    if dir.exists() {
        drop_staging(&dir)?;
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    write(&dir)?;
    let state_tmp = dir.join(format!("{STATE_FILE}.part"));
    std::fs::write(&state_tmp, serde_json::to_string_pretty(state)?).with_context(|| format!("writing {}", state_tmp.display()))?;
    std::fs::rename(&state_tmp, dir.join(STATE_FILE))?;
    move_into_place(out)
}

/// Rename the staged files into `out`, `state.json` last, and remove the staging folder.
fn move_into_place(out: &Path) -> Result<()> {
    let dir = staging(out);
    let mut names: Vec<_> = std::fs::read_dir(&dir)?.map(|e| e.map(|e| e.file_name())).collect::<Result<_, _>>()?;
    names.sort_by_key(|n| n == STATE_FILE);
    for n in names {
        std::fs::rename(dir.join(&n), out.join(&n)).with_context(|| format!("moving {} into {}", n.to_string_lossy(), out.display()))?;
    }
    std::fs::remove_dir(&dir).with_context(|| format!("removing {}", dir.display()))
}

/// Finish or drop a commit that a kill interrupted. Returns what it did, for the log.
pub fn recover(out: &Path) -> Result<Option<&'static str>> {
    let dir = staging(out);
    if !dir.exists() {
        return Ok(None);
    }
    if dir.join(STATE_FILE).exists() {
        move_into_place(out)?;
        Ok(Some("finished an interrupted checkpoint"))
    } else {
        drop_staging(&dir)?;
        Ok(Some("dropped a half-written checkpoint; resuming from the one before"))
    }
}

/// Cut the JSON-lines metrics log back to the checkpoint: keep the rows whose `step` is at most `through_step`.
/// A run killed after its last checkpoint logged rows (the next epoch's training losses, maybe its validation,
/// maybe a torn last line) that the resumed run logs again; they are dropped, so that each step appears once.
/// Returns how many lines were dropped. The log is replaced by rename, so a kill here leaves the old one.
pub fn trim_log(path: &Path, through_step: u64) -> Result<usize> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(0) };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| serde_json::from_str::<serde_json::Value>(l).ok().and_then(|v| v["step"].as_u64()).is_some_and(|s| s <= through_step))
        .collect();
    let dropped = text.lines().count() - kept.len();
    if dropped > 0 {
        let part = path.with_file_name(format!("{}.part", path.file_name().and_then(|n| n.to_str()).unwrap_or("log")));
        std::fs::write(&part, kept.iter().map(|l| format!("{l}\n")).collect::<String>()).with_context(|| format!("writing {}", part.display()))?;
        std::fs::rename(&part, path).with_context(|| format!("replacing {}", path.display()))?;
    }
    Ok(dropped)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read(p: &Path) -> String {
        std::fs::read_to_string(p).unwrap()
    }

    /// Commit `files` (name, contents) with `{"epoch": epoch}`.
    fn commit_epoch(out: &Path, epoch: usize, files: &[(&str, &str)]) {
        commit(out, &serde_json::json!({"epoch": epoch}), |d| files.iter().try_for_each(|(n, c)| Ok(std::fs::write(d.join(n), c)?))).unwrap();
    }

    /// Leave `files` in the staging folder, as a process killed mid-commit does.
    fn stage_by_hand(out: &Path, files: &[(&str, &str)]) {
        std::fs::create_dir(staging(out)).unwrap();
        for (n, c) in files {
            std::fs::write(staging(out).join(n), c).unwrap();
        }
    }

    #[test]
    fn commit_replaces_the_whole_set() {
        let out = tempfile::tempdir().unwrap();
        commit_epoch(out.path(), 1, &[("w.bin", "weights 1")]);
        commit_epoch(out.path(), 2, &[("w.bin", "weights 2")]);
        assert_eq!(read(&out.path().join("w.bin")), "weights 2");
        assert!(read(&out.path().join(STATE_FILE)).contains("\"epoch\": 2"));
        assert!(!staging(out.path()).exists());
    }

    #[test]
    fn a_kill_before_the_state_is_staged_rolls_back() {
        let out = tempfile::tempdir().unwrap();
        commit_epoch(out.path(), 1, &[("w.bin", "weights 1")]);
        // Epoch 2's weights were staged, then the process died before its state.json.
        stage_by_hand(out.path(), &[("w.bin", "weights 2, half")]);
        assert!(recover(out.path()).unwrap().is_some());
        assert_eq!(read(&out.path().join("w.bin")), "weights 1");
        assert!(read(&out.path().join(STATE_FILE)).contains("\"epoch\": 1"));
        assert!(!staging(out.path()).exists());
    }

    #[test]
    fn a_kill_between_the_renames_rolls_forward() {
        let out = tempfile::tempdir().unwrap();
        commit_epoch(out.path(), 1, &[("a.bin", "a 1"), ("b.bin", "b 1")]);
        // Epoch 2 was staged whole, and only `a.bin` had been moved when the process died.
        stage_by_hand(out.path(), &[("b.bin", "b 2"), (STATE_FILE, "{\"epoch\": 2}")]);
        std::fs::write(out.path().join("a.bin"), "a 2").unwrap();
        assert!(recover(out.path()).unwrap().is_some());
        assert_eq!((read(&out.path().join("a.bin")), read(&out.path().join("b.bin"))), ("a 2".into(), "b 2".into()));
        assert!(read(&out.path().join(STATE_FILE)).contains("\"epoch\": 2"));
        assert_eq!(recover(out.path()).unwrap(), None);
    }

    #[test]
    fn the_log_is_cut_back_to_the_checkpoint() {
        let out = tempfile::tempdir().unwrap();
        let log = out.path().join("metrics.jsonl");
        // Checkpoint at step 20; then epoch 2's rows up to step 35 and a line the kill tore.
        let rows = ["{\"kind\":\"train\",\"step\":10}", "{\"kind\":\"val\",\"step\":20}", "{\"kind\":\"train\",\"step\":30}", "{\"kind\":\"val\",\"step\":35}", "{\"kind\":\"tr"];
        std::fs::write(&log, rows.join("\n")).unwrap();
        assert_eq!(trim_log(&log, 20).unwrap(), 3);
        assert_eq!(read(&log), format!("{}\n{}\n", rows[0], rows[1]));
        assert_eq!(trim_log(&log, 20).unwrap(), 0);
        assert_eq!(trim_log(&out.path().join("absent.jsonl"), 20).unwrap(), 0);
    }
}
