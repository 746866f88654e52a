//! The `endfuser` command line: one file per subcommand; each turns its arguments into the library's configs.
mod bench;
mod common;
mod config;
mod eval;
mod features;
mod infer;
mod recordings;
mod samples;
mod scene;
mod sim;

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "endfuser", version, about = "EnDfuser diffusion-ensemble planner (TransFuser++ backbone) on libtorch")]
pub struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Plan one frame from an image file and a point-cloud file; prints JSON.
    Infer(infer::InferArgs),
    /// The paper's runtime table (steps × N) with a per-stage split.
    Bench(bench::BenchArgs),
    /// Parity tool: dump backbone stages, memory and one DDIM run to safetensors.
    Features(features::FeaturesArgs),
    /// The ROS 2 node (also installed as `endfuser_node`): `endfuser node --ros-args --params-file f.yaml ...`
    Node {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// The synthetic world: towns, pictures, TF++-layout data, closed-loop evaluation, the ROS 2 world node.
    Sim {
        #[command(subcommand)]
        cmd: sim::SimCmd,
    },
    /// The node recorder's segments: list them (cause, duration, peak σ²_s), or export one to the TF++ layout.
    Recordings(recordings::RecordingsArgs),
    /// Dump route folders' training samples after the node's preprocessing, to safetensors.
    Samples(samples::SamplesArgs),
    /// Print a preset's model config as YAML (the format of the weights sidecar).
    Config {
        #[arg(default_value = "lite")]
        preset: String,
    },
    /// The node's topics (name, type, QoS, direction) as JSON, from the table the node is wired from.
    Topics,
    /// Write the generated static test scene (camera PNG + KITTI .bin point cloud).
    Scene {
        #[arg(long, default_value = "results/scene")]
        out_dir: PathBuf,
    },
}

impl Cli {
    pub fn is_node(&self) -> bool {
        matches!(self.cmd, Cmd::Node { .. })
    }
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Infer(a) => infer::run(a),
        Cmd::Bench(a) => bench::run(a),
        Cmd::Features(a) => features::run(a),
        Cmd::Scene { out_dir } => scene::run(&out_dir),
        Cmd::Sim { cmd } => sim::run(cmd),
        Cmd::Node { args } => endfuser::ros::node::run(args),
        Cmd::Samples(a) => samples::run(a),
        Cmd::Recordings(a) => recordings::run(a),
        Cmd::Config { preset } => config::run(&preset),
        Cmd::Topics => {
            println!("{}", serde_json::to_string_pretty(endfuser::ros::topics::TOPICS)?);
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn the_command_line_is_well_formed() {
        Cli::command().debug_assert();
    }

    #[test]
    fn sampling_flags_parse_into_the_planners_settings() {
        let parse = |extra: &[&str]| match Cli::try_parse_from(["endfuser", "infer", "--image", "i.png", "--points", "p.bin", "--target", "20,1"].iter().chain(extra)) {
            Ok(Cli { cmd: Cmd::Infer(a) }) => a,
            Ok(_) => unreachable!("parsed `infer` as another command"),
            Err(e) => panic!("{e}"),
        };
        let p = parse(&[]).sampling_planning();
        assert_eq!((p.lambda, p.selection, p.speed_source), (Some(0.4), endfuser::planning::Selection::Random, endfuser::planning::SpeedSource::Selected));
        let p = parse(&["--lambda", "none", "--selection", "medoid", "--speed-from", "median"]).sampling_planning();
        assert_eq!((p.lambda, p.selection, p.speed_source), (None, endfuser::planning::Selection::Medoid, endfuser::planning::SpeedSource::Median));
        assert_eq!(parse(&["--lambda", "0.3"]).sampling_planning().lambda, Some(0.3));
        let bad = Cli::try_parse_from(["endfuser", "infer", "--image", "i", "--points", "p", "--target", "1,2", "--lambda", "high"]).err().expect("refused");
        assert!(bad.to_string().contains("--lambda"), "{bad}");
        let bad = Cli::try_parse_from(["endfuser", "sim", "eval", "--agent", "driver"]).err().expect("refused");
        assert!(bad.to_string().contains("expert"), "the error lists the agents: {bad}");
    }
}
