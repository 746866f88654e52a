//! `endfuser`: see [`cli`] for the subcommands.
mod cli;

use clap::Parser;

fn main() -> anyhow::Result<()> {
    let cli = cli::Cli::parse();
    // The node sets up its own logging from `--ros-args --log-level`.
    if !cli.is_node() {
        endfuser::ros::logging::init(&Default::default());
    }
    cli::run(cli)
}
