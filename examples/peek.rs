//! What the camera sees where an evaluation drive went wrong: drive an evaluation or dev route with the expert and,
//! at the first tick within 1 m of a world point (the x, y of an `--uncertainty-log` row), save the camera image and
//! print the expert's situation and the actors within 40 m.
//!
//!     cargo run --release --example peek -- <route seed> <x> <y> <out.png>
//!
//! The expert keeps to its lane, so a point the model reached off the lane may never come within 1 m.
use anyhow::{bail, Context, Result};
use endfuser::sim::agents::ExpertAgent;
use endfuser::sim::episode::{Agent, Episode, EpisodeConfig, Needs};
use endfuser::sim::eval::{dev_set, eval_set};

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [route, x, y, out] = args.as_slice() else { bail!("usage: peek <route seed> <x> <y> <out.png>") };
    let (route, x, y): (u64, f64, f64) = (route.parse()?, x.parse()?, y.parse()?);
    let (town, route_seed, scenarios) = eval_set().into_iter().chain(dev_set()).find(|s| s.1 == route).with_context(|| format!("route {route} is in neither the evaluation nor the dev set"))?;
    let mut ep = Episode::new(EpisodeConfig::evaluation(town, route_seed, scenarios));
    let mut expert = ExpertAgent::new(&ep);
    while !ep.finished() {
        let p = ep.pose();
        if (p.x - x).hypot(p.y - y) < 1.0 {
            let rgb = ep.observe(Needs { lidar: false, camera: true }).rgb.context("no camera image")?;
            image::RgbImage::from_raw(ep.camera.width as u32, ep.camera.height as u32, rgb).context("image size")?.save(out)?;
            println!("t {:.1} s, pose {p:?}, speed {:.2} m/s\n{:?}", ep.world.time, ep.world.ego.v, ep.world.ego_situation());
            let near = |q: [f64; 2]| (q[0] - x).hypot(q[1] - y) < 40.0;
            ep.world.vehicles.iter().filter(|v| near(v.pose().0)).for_each(|v| println!("vehicle at {:?}, {:.1} m/s", v.pose().0, v.v));
            ep.world.walkers.iter().filter(|w| near(w.position())).for_each(|w| println!("walker at {:?}", w.position()));
            println!("wrote {out}");
            return Ok(());
        }
        let obs = ep.observe(Needs::default());
        let d = expert.act(&ep, &obs)?;
        ep.step(d.control);
    }
    bail!("the expert's drive never came within 1 m of ({x}, {y})")
}
