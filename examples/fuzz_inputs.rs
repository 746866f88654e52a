//! Fuzz every input the node accepts from a peer (`endfuser::ros::fuzz`) for a time budget per target, `--jobs`
//! targets at a time, and print a table of executions and crashes. A benchmark, not a test: the test suite runs a
//! short smoke pass of the same targets.
//!
//!     cargo run --release --example fuzz_inputs -- --seconds 600 --jobs 2 --json results/fuzz_inputs.json
use anyhow::Result;
use clap::Parser;
use endfuser::ros::fuzz::{fuzz, RunStats, TARGETS};
use std::time::{Duration, Instant};

#[derive(Parser)]
struct Args {
    /// Seconds per target.
    #[arg(long, default_value_t = 600.0)]
    seconds: f64,
    /// Targets fuzzed at once (one thread each).
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// Only these targets (default: all).
    #[arg(long, value_delimiter = ',')]
    targets: Vec<String>,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Also write the table as JSON here.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
}

fn main() -> Result<()> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("off")).init();
    let a = Args::parse();
    let targets: Vec<String> = if a.targets.is_empty() { TARGETS.iter().map(|s| s.to_string()).collect() } else { a.targets.clone() };
    let cpu = std::fs::read_to_string("/proc/cpuinfo").ok().and_then(|c| c.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())).unwrap_or_default();
    println!("CPU: {cpu}; {} s per target, {} at a time", a.seconds, a.jobs);
    let bars = indicatif::MultiProgress::new();
    let style = indicatif::ProgressStyle::with_template("{prefix:>14} [{bar:30}] {elapsed}/{msg}").unwrap();
    let mut results: Vec<(String, RunStats, f64)> = vec![];
    for chunk in targets.chunks(a.jobs.max(1)) {
        let handles: Vec<_> = chunk
            .iter()
            .map(|t| {
                let (t, secs, seed) = (t.clone(), a.seconds, a.seed);
                let bar = bars.add(indicatif::ProgressBar::new((secs * 10.0) as u64).with_style(style.clone()).with_prefix(t.clone()).with_message(format!("{secs:.0}s")));
                std::thread::spawn(move || {
                    tch::set_num_threads(1); // one core per target (OpenMP settings are per thread)
                    let start = Instant::now();
                    let budget = Duration::from_secs_f64(secs);
                    let s = fuzz(&t, seed, |n| {
                        if n % 256 == 0 {
                            bar.set_position((start.elapsed().as_secs_f64() * 10.0) as u64);
                        }
                        start.elapsed() >= budget
                    });
                    bar.finish();
                    (t, s, start.elapsed().as_secs_f64())
                })
            })
            .collect();
        for h in handles {
            results.push(h.join().map_err(|_| anyhow::anyhow!("a fuzz thread died"))?);
        }
    }
    println!("\n| target | seconds | executions | exec/s | undecodable | refused | accepted | crashes |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    for (t, s, secs) in &results {
        println!("| {t} | {secs:.0} | {} | {:.0} | {} | {} | {} | {} |", s.execs, s.execs as f64 / secs, s.undecodable, s.refused, s.accepted, s.crashes);
    }
    if let Some(p) = &a.json {
        let rows: Vec<_> = results
            .iter()
            .map(|(t, s, secs)| serde_json::json!({"target": t, "seconds": secs, "executions": s.execs, "undecodable": s.undecodable, "refused": s.refused, "accepted": s.accepted, "crashes": s.crashes}))
            .collect();
        std::fs::write(p, serde_json::to_string_pretty(&serde_json::json!({"cpu": cpu, "seed": a.seed, "targets": rows}))?)?;
    }
    let crashes: u64 = results.iter().map(|r| r.1.crashes).sum();
    anyhow::ensure!(crashes == 0, "{crashes} crashes");
    Ok(())
}
