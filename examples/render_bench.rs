//! Camera and LiDAR cost per frame along the first evaluation route, driven by the expert (single thread), and a
//! checksum of every image and sweep, so that a renderer optimisation can show that it changed no pixel:
//!     cargo run --release --example render_bench [frames]
use endfuser::sim::agents::ExpertAgent;
use endfuser::sim::episode::{Agent, Episode, EpisodeConfig, Needs, SensorNoise};
use endfuser::sim::eval::eval_set;
use endfuser::sim::town::TownConfig;
use std::hash::Hasher;

fn main() -> anyhow::Result<()> {
    let frames: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(40);
    let (town, route, scenarios) = eval_set().remove(0);
    let mut ep = Episode::new(EpisodeConfig { town: TownConfig { seed: town, ..Default::default() }, route_seed: route, vehicles: 12, walkers: 6, max_seconds: 0.0, scenarios, noise: SensorNoise::default(), route_targets: Default::default() });
    let mut expert = ExpertAgent::new(&ep);
    let mut hash = std::collections::hash_map::DefaultHasher::new();
    let mut sensing = 0.0;
    // One frame every 5 ticks (4 Hz), like the dataset writer, so the frames see different parts of the route.
    for _ in 0..frames {
        let t0 = std::time::Instant::now();
        let obs = ep.observe(Needs { lidar: true, camera: true });
        sensing += t0.elapsed().as_secs_f64();
        hash.write(obs.rgb.as_deref().unwrap_or_default());
        for p in obs.sweep.as_deref().unwrap_or_default() {
            p.iter().for_each(|v| hash.write_u32(v.to_bits()));
        }
        for _ in 0..5 {
            let d = expert.act(&ep, &obs)?;
            ep.step(d.control);
        }
    }
    println!(
        "{frames} frames: camera {:.1} ms, LiDAR half sweep {:.1} ms, total {:.1} ms per frame; sensor checksum {:016x}",
        1e3 * ep.camera_s / frames as f64,
        1e3 * ep.lidar_s / frames as f64,
        1e3 * sensing / frames as f64,
        hash.finish()
    );
    Ok(())
}
