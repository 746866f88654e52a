//! `endfuser train`: train EnDfuser on TF++-layout data (ours from `sim collect`, or the public TF++ dataset).
use anyhow::{Context, Result};
use clap::Args;
use endfuser::model::parse_device;
use endfuser::train::TrainConfig;
use std::path::Path;
use tch::Device;

#[derive(Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub config: TrainConfig,
    /// Continue from <out>/checkpoint.safetensors.
    #[arg(long)]
    pub resume: bool,
    /// cpu, cuda or cuda:N (default: cuda when available).
    #[arg(long)]
    pub device: Option<String>,
    #[arg(long)]
    pub threads: Option<i32>,
}

/// Draws `curves.png` from the run's metrics when the project's Python is there.
const PLOT: &str = "tools/plot_training.py";

pub fn run(a: TrainArgs) -> Result<()> {
    if let Some(t) = a.threads {
        tch::set_num_threads(t);
    }
    let device = match &a.device {
        Some(d) => parse_device(d).context("--device")?,
        None => Device::cuda_if_available(),
    };
    log::info!("training on {device:?}");
    let cfg = a.config;
    let last = endfuser::train::train(&cfg, device, a.resume)?;
    println!("wrote {} (metrics in {})", last.display(), cfg.out.join("metrics.jsonl").display());
    let (plot, py) = (Path::new(PLOT), Path::new(".venv/bin/python"));
    if plot.exists() && py.exists() {
        let st = std::process::Command::new(py).arg(plot).arg(cfg.out.join("metrics.jsonl")).arg(cfg.out.join("curves.png")).status();
        if !st.is_ok_and(|s| s.success()) {
            log::warn!("plotting the curves failed ({})", plot.display());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::{Cli, Cmd};
    use super::*;
    use clap::Parser;

    fn train_args(extra: &[&str]) -> Result<TrainArgs, clap::Error> {
        let argv = ["endfuser", "train", "--data", "d", "--out", "o"].iter().chain(extra).copied();
        match Cli::try_parse_from(argv)?.cmd {
            Cmd::Train(a) => Ok(a),
            _ => unreachable!("parsed `train` as another command"),
        }
    }

    #[test]
    fn frame_stride_defaults_to_one_and_refuses_zero() {
        assert_eq!(train_args(&[]).unwrap().config.frame_stride, 1);
        assert_eq!(train_args(&["--frame-stride", "3"]).unwrap().config.frame_stride, 3);
        let err = train_args(&["--frame-stride", "0"]).err().expect("a stride of 0 must be refused");
        assert!(err.to_string().contains("--frame-stride"), "the error names the flag: {err}");
    }

    #[test]
    fn the_command_line_defaults_are_the_configs() {
        let a = train_args(&[]).unwrap();
        let want = TrainConfig { data: vec!["d".into()], out: "o".into(), ..TrainConfig::default() };
        assert_eq!(serde_yaml::to_string(&a.config).unwrap(), serde_yaml::to_string(&want).unwrap());
        let b = train_args(&["--lr-milestones", "3,5", "--epochs", "2", "--all-routes"]).unwrap().config;
        assert_eq!((b.lr_milestones, b.epochs, b.all_routes), (vec![3, 5], 2, true));
    }
}
