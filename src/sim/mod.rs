//! The synthetic driving world, built up from its sensor geometry: boxes on a ground plane, ray-cast camera and
//! LiDAR in the TF++ rig; seeded towns and routes; vehicle dynamics, IDM traffic, light cycles, pedestrians and the
//! rule-based expert; scripted scenarios; closed-loop episodes driven by an agent (the expert, the model or the
//! waypoint oracle), scored like CARLA leaderboard 1.0; data collection in the TF++ layout and rosbags; the
//! evaluation harness; and the world as a ROS 2 node.
pub mod agents;
pub mod bev;
pub mod collect;
pub mod dynamics;
pub mod episode;
pub mod eval;
pub mod geometry;
pub mod pictures;
pub mod ros_bridge;
pub mod scenarios;
pub mod scoring;
pub mod sensors;
pub mod town;
pub mod world;

/// Run `work(i)` for i in 0..n on `jobs` threads with a progress bar; results in index order.
pub fn parallel<T: Send>(n: usize, jobs: usize, what: &str, work: impl Fn(usize) -> anyhow::Result<T> + Sync) -> anyhow::Result<Vec<T>> {
    let bar = indicatif::ProgressBar::new(n as u64);
    bar.set_style(indicatif::ProgressStyle::with_template(&format!("{{bar:40}} {{pos}}/{{len}} {what} {{elapsed_precise}} eta {{eta}} {{msg}}")).unwrap());
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results = std::sync::Mutex::new(vec![]);
    std::thread::scope(|sc| {
        for _ in 0..jobs.max(1) {
            sc.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                if i >= n {
                    break;
                }
                let r = work(i);
                bar.inc(1);
                results.lock().unwrap_or_else(|e| e.into_inner()).push((i, r));
            });
        }
    });
    bar.finish();
    let mut rows = results.into_inner().unwrap_or_else(|e| e.into_inner());
    rows.sort_by_key(|r| r.0);
    rows.into_iter().map(|(_, r)| r).collect()
}
