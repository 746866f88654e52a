//! Camera and LiDAR cost per frame on the first evaluation route's start (single thread):
//!     cargo run --release --example render_bench [frames]
use endfuser::sim::episode::{eval_set, Episode, EpisodeConfig, Needs, SensorNoise};
use endfuser::sim::town::TownConfig;

fn main() {
    let frames: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(40);
    let (town, route, scenarios) = eval_set().remove(0);
    let mut ep = Episode::new(EpisodeConfig { town: TownConfig { seed: town, ..Default::default() }, route_seed: route, vehicles: 12, walkers: 6, max_seconds: 0.0, scenarios, noise: SensorNoise::default() });
    let t0 = std::time::Instant::now();
    for _ in 0..frames {
        std::hint::black_box(ep.observe(Needs { lidar: true, camera: true }));
    }
    let total = t0.elapsed().as_secs_f64();
    println!("{frames} frames: camera {:.1} ms, LiDAR half sweep {:.1} ms, total {:.1} ms per frame", 1e3 * ep.camera_s / frames as f64, 1e3 * ep.lidar_s / frames as f64, 1e3 * total / frames as f64);
}
