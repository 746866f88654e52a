//! Procedural towns (seeded): a jittered grid road graph with some links removed (so both 3- and 4-way junctions
//! occur), two-way roads with one lane per direction plus a parking strip, sidewalks, buildings on the blocks,
//! parked cars at the curb and traffic-light poles at junctions. Routes are target points about 30 m apart.
use super::geometry::{Box3, Class, Scene};
use rand::{Rng, SeedableRng};
use std::collections::VecDeque;
use std::sync::Arc;

#[derive(Debug, Clone, PartialEq)]
pub struct TownConfig {
    pub nx: usize,
    pub ny: usize,
    /// Junction spacing (m) before jitter.
    pub spacing: f64,
    pub jitter: f64,
    /// Probability of removing a road link (connectivity is always kept).
    pub drop_link: f64,
    pub lane_width: f64,
    pub parking_width: f64,
    pub sidewalk_width: f64,
    /// Parked cars per 100 m of curb.
    pub parked_per_100m: f64,
    pub seed: u64,
}

impl Default for TownConfig {
    fn default() -> Self {
        Self { nx: 4, ny: 4, spacing: 90.0, jitter: 12.0, drop_link: 0.25, lane_width: 3.5, parking_width: 2.5, sidewalk_width: 2.5, parked_per_100m: 3.0, seed: 0 }
    }
}

/// The static part of a town.
#[derive(Debug, Clone)]
pub struct Town {
    pub cfg: TownConfig,
    pub nodes: Vec<[f64; 2]>,
    /// Undirected road links (node indices).
    pub links: Vec<(usize, usize)>,
    pub boxes: Vec<Box3>,
    /// Traffic-light heads: (junction node, position, the link the approach comes from).
    pub lights: Vec<(usize, [f64; 2], usize)>,
}

fn seg_dist(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> (f64, f64) {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = dx * dx + dy * dy;
    let t = (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0);
    let (qx, qy) = (a[0] + t * dx, a[1] + t * dy);
    (((p[0] - qx).powi(2) + (p[1] - qy).powi(2)).sqrt(), t * l2.sqrt())
}

impl Town {
    pub fn road_half_width(&self) -> f64 {
        self.cfg.lane_width + self.cfg.parking_width
    }

    pub fn generate(cfg: TownConfig) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed);
        let id = |i: usize, j: usize| j * cfg.nx + i;
        let nodes: Vec<[f64; 2]> = (0..cfg.ny)
            .flat_map(|j| (0..cfg.nx).map(move |i| (i, j)))
            .map(|(i, j)| [i as f64 * cfg.spacing + rng.gen_range(-cfg.jitter..=cfg.jitter), j as f64 * cfg.spacing + rng.gen_range(-cfg.jitter..=cfg.jitter)])
            .collect();
        let mut links = vec![];
        for j in 0..cfg.ny {
            for i in 0..cfg.nx {
                if i + 1 < cfg.nx {
                    links.push((id(i, j), id(i + 1, j)));
                }
                if j + 1 < cfg.ny {
                    links.push((id(i, j), id(i, j + 1)));
                }
            }
        }
        // Remove links at random while the graph stays connected and no junction drops below degree 2.
        let mut order: Vec<usize> = (0..links.len()).collect();
        for k in (1..order.len()).rev() {
            order.swap(k, rng.gen_range(0..=k));
        }
        let mut keep = vec![true; links.len()];
        for &k in &order {
            if !rng.gen_bool(cfg.drop_link) {
                continue;
            }
            keep[k] = false;
            let deg = |n: usize, keep: &[bool]| links.iter().zip(keep).filter(|(l, &kp)| kp && (l.0 == n || l.1 == n)).count();
            if deg(links[k].0, &keep) < 2 || deg(links[k].1, &keep) < 2 || !connected(nodes.len(), &links, &keep) {
                keep[k] = true;
            }
        }
        let links: Vec<(usize, usize)> = links.into_iter().zip(&keep).filter(|(_, &k)| k).map(|(l, _)| l).collect();
        let mut town = Self { cfg, nodes, links, boxes: vec![], lights: vec![] };
        town.furnish(&mut rng);
        town
    }

    /// Nearest road link to a point: (distance to its centre line, link index, arc position along it).
    pub fn nearest_link(&self, p: [f64; 2]) -> (f64, usize, f64) {
        self.links
            .iter()
            .enumerate()
            .map(|(k, &(a, b))| {
                let (d, s) = seg_dist(p, self.nodes[a], self.nodes[b]);
                (d, k, s)
            })
            .min_by(|x, y| x.0.total_cmp(&y.0))
            .unwrap()
    }

    fn degree(&self, n: usize) -> usize {
        self.links.iter().filter(|l| l.0 == n || l.1 == n).count()
    }

    /// Buildings on the blocks, parked cars at the curbs, light poles at junctions.
    fn furnish(&mut self, rng: &mut impl Rng) {
        let hw = self.road_half_width();
        let clear = hw + self.cfg.sidewalk_width + 1.0;
        // Buildings: sample candidate footprints on a 12 m lattice and keep those clear of every road.
        let (mut minx, mut miny, mut maxx, mut maxy) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for n in &self.nodes {
            minx = minx.min(n[0]);
            miny = miny.min(n[1]);
            maxx = maxx.max(n[0]);
            maxy = maxy.max(n[1]);
        }
        let mut x = minx - 30.0;
        while x < maxx + 30.0 {
            let mut y = miny - 30.0;
            while y < maxy + 30.0 {
                let half: [f64; 2] = [rng.gen_range(3.0..5.5), rng.gen_range(3.0..5.5)];
                let c = [x + rng.gen_range(-1.0..1.0), y + rng.gen_range(-1.0..1.0)];
                let (d, _, _) = self.nearest_link(c);
                if d > clear + half[0].hypot(half[1]) && d < clear + 25.0 {
                    let h = rng.gen_range(4.0..14.0);
                    let g = rng.gen_range(120..200u8);
                    self.boxes.push(Box3 { center: [c[0], c[1], h / 2.0], half: [half[0], half[1], h / 2.0], yaw: 0.0, color: [g, g - 20, g - 40], class: Class::Building });
                }
                y += 12.0;
            }
            x += 12.0;
        }
        // Parked cars in the parking strips (both sides), away from junctions.
        for k in 0..self.links.len() {
            let (a, b) = self.links[k];
            let (pa, pb) = (self.nodes[a], self.nodes[b]);
            let len = (pb[0] - pa[0]).hypot(pb[1] - pa[1]);
            let dir = [(pb[0] - pa[0]) / len, (pb[1] - pa[1]) / len];
            let yaw = dir[1].atan2(dir[0]);
            let n_cars = (len / 100.0 * self.cfg.parked_per_100m).round() as usize;
            for _ in 0..n_cars {
                let s = rng.gen_range(20.0..(len - 20.0).max(21.0));
                let side = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
                let off = side * (self.cfg.lane_width + self.cfg.parking_width / 2.0);
                let c = [pa[0] + dir[0] * s - dir[1] * off, pa[1] + dir[1] * s + dir[0] * off];
                let color = [[200, 40, 40], [40, 60, 200], [220, 220, 220], [30, 30, 30], [60, 160, 60]][rng.gen_range(0..5)];
                self.boxes.push(Box3 { center: [c[0], c[1], 0.75], half: [2.2, 0.95, 0.75], yaw, color, class: Class::Vehicle });
            }
        }
        // Traffic lights: one head per approach at junctions of degree ≥ 3, on the approach's right curb.
        for n in 0..self.nodes.len() {
            if self.degree(n) < 3 {
                continue;
            }
            for (k, &(a, b)) in self.links.iter().enumerate() {
                let other = if a == n { b } else if b == n { a } else { continue };
                let (pn, po) = (self.nodes[n], self.nodes[other]);
                let len = (pn[0] - po[0]).hypot(pn[1] - po[1]);
                let dir = [(pn[0] - po[0]) / len, (pn[1] - po[1]) / len]; // travel direction into the junction
                let back = hw + 3.0;
                let right = [dir[1], -dir[0]];
                let p = [pn[0] - dir[0] * back + right[0] * (hw + 0.8), pn[1] - dir[1] * back + right[1] * (hw + 0.8)];
                self.boxes.push(Box3 { center: [p[0], p[1], 2.5], half: [0.15, 0.15, 2.5], yaw: 0.0, color: [60, 60, 60], class: Class::Pole });
                self.lights.push((n, p, k));
            }
        }
    }

    /// Ground paint: asphalt, a dashed centre line, solid lane edges, parking strips, sidewalks, grass.
    pub fn ground_paint(&self) -> Arc<dyn Fn(f64, f64) -> [u8; 3] + Send + Sync> {
        let nodes = self.nodes.clone();
        let links = self.links.clone();
        let (lw, hw, sw) = (self.cfg.lane_width, self.road_half_width(), self.cfg.sidewalk_width);
        Arc::new(move |x, y| {
            let mut best = (f64::MAX, 0.0, 0.0, 0.0);
            for &(a, b) in &links {
                let (d, s) = seg_dist([x, y], nodes[a], nodes[b]);
                if d < best.0 {
                    let len = (nodes[b][0] - nodes[a][0]).hypot(nodes[b][1] - nodes[a][1]);
                    best = (d, s, len, 0.0);
                }
            }
            let (d, s, len, _) = best;
            let near_end = s < hw + 2.0 || s > len - hw - 2.0; // inside or next to a junction: no markings
            if d < hw {
                if !near_end && d < 0.12 && (s / 3.0).floor() as i64 % 2 == 0 {
                    [235, 235, 235]
                } else if !near_end && (d - lw).abs() < 0.08 {
                    [220, 220, 220]
                } else {
                    [70, 70, 74]
                }
            } else if d < hw + sw {
                [165, 160, 150]
            } else {
                [80, 130, 60]
            }
        })
    }

    pub fn scene(&self) -> Scene {
        let paint = self.ground_paint();
        let mut s = Scene::new(Box::new(move |x, y| paint(x, y)));
        s.boxes = self.boxes.clone();
        s.build_index();
        s
    }

    /// Shortest path (in links) between two junctions, breadth first.
    pub fn path(&self, from: usize, to: usize) -> Option<Vec<usize>> {
        let mut prev = vec![usize::MAX; self.nodes.len()];
        let mut q = VecDeque::from([from]);
        prev[from] = from;
        while let Some(n) = q.pop_front() {
            if n == to {
                let mut p = vec![to];
                while *p.last().unwrap() != from {
                    p.push(prev[*p.last().unwrap()]);
                }
                p.reverse();
                return Some(p);
            }
            for &(a, b) in &self.links {
                let m = if a == n { b } else if b == n { a } else { continue };
                if prev[m] == usize::MAX {
                    prev[m] = n;
                    q.push_back(m);
                }
            }
        }
        None
    }

    /// A route through the junction sequence as dense points on the right-hand lane centre (about 1 m apart).
    /// Inside junctions the lane centres are joined by quadratic Bézier turns whose control point is where the two
    /// lane lines cross, so the path is smooth enough to follow.
    pub fn lane_route(&self, junctions: &[usize]) -> Vec<[f64; 2]> {
        let off = self.cfg.lane_width / 2.0;
        let trim = self.road_half_width() + 2.0;
        // Per link: start, end (trimmed inside interior junctions), direction.
        let n = junctions.len().saturating_sub(1);
        let lanes: Vec<([f64; 2], [f64; 2], [f64; 2])> = (0..n)
            .map(|i| {
                let (a, b) = (self.nodes[junctions[i]], self.nodes[junctions[i + 1]]);
                let len = (b[0] - a[0]).hypot(b[1] - a[1]);
                let d = [(b[0] - a[0]) / len, (b[1] - a[1]) / len];
                let r = [d[1], -d[0]];
                let t0 = if i == 0 { 0.0 } else { trim };
                let t1 = if i + 1 == n { 0.0 } else { trim };
                let p = |t: f64| [a[0] + d[0] * t + r[0] * off, a[1] + d[1] * t + r[1] * off];
                (p(t0), p(len - t1), d)
            })
            .collect();
        let mut pts: Vec<[f64; 2]> = vec![];
        let line = |p: [f64; 2], q: [f64; 2], pts: &mut Vec<[f64; 2]>| {
            let len = (q[0] - p[0]).hypot(q[1] - p[1]);
            let k = len.ceil().max(1.0) as usize;
            for i in 0..k {
                let t = i as f64 / k as f64;
                pts.push([p[0] + (q[0] - p[0]) * t, p[1] + (q[1] - p[1]) * t]);
            }
        };
        for i in 0..n {
            let (s0, e0, d0) = lanes[i];
            line(s0, e0, &mut pts);
            if i + 1 < n {
                let (s1, _, d1) = lanes[i + 1];
                // Control point: intersection of the two lane lines (midpoint when they are nearly parallel).
                let den = d0[0] * d1[1] - d0[1] * d1[0];
                let ctrl = if den.abs() < 0.2 {
                    [(e0[0] + s1[0]) / 2.0, (e0[1] + s1[1]) / 2.0]
                } else {
                    let t = ((s1[0] - e0[0]) * d1[1] - (s1[1] - e0[1]) * d1[0]) / den;
                    [e0[0] + d0[0] * t, e0[1] + d0[1] * t]
                };
                let k = 12;
                for j in 0..k {
                    let t = j as f64 / k as f64;
                    let u = 1.0 - t;
                    pts.push([u * u * e0[0] + 2.0 * u * t * ctrl[0] + t * t * s1[0], u * u * e0[1] + 2.0 * u * t * ctrl[1] + t * t * s1[1]]);
                }
            }
        }
        if let Some(last) = lanes.last() {
            pts.push(last.1);
        }
        pts
    }

    /// Target points about `spacing` m apart along a dense route (the first is the route start).
    pub fn target_points(dense: &[[f64; 2]], spacing: f64) -> Vec<[f64; 2]> {
        let mut out = vec![dense[0]];
        let mut acc = 0.0;
        for w in dense.windows(2) {
            acc += (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            if acc >= spacing {
                out.push(w[1]);
                acc = 0.0;
            }
        }
        if out.last() != dense.last() {
            out.push(*dense.last().unwrap());
        }
        out
    }

    /// A seeded route between two junctions at least `min_hops` apart.
    pub fn random_route(&self, seed: u64, min_hops: usize) -> Vec<usize> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        loop {
            let a = rng.gen_range(0..self.nodes.len());
            let b = rng.gen_range(0..self.nodes.len());
            if let Some(p) = self.path(a, b) {
                if p.len() > min_hops {
                    return p;
                }
            }
        }
    }
}

fn connected(n: usize, links: &[(usize, usize)], keep: &[bool]) -> bool {
    let mut seen = vec![false; n];
    let mut stack = vec![0];
    seen[0] = true;
    while let Some(v) = stack.pop() {
        for (l, &k) in links.iter().zip(keep) {
            if !k {
                continue;
            }
            let w = if l.0 == v { l.1 } else if l.1 == v { l.0 } else { continue };
            if !seen[w] {
                seen[w] = true;
                stack.push(w);
            }
        }
    }
    seen.into_iter().all(|s| s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn towns_are_seeded_connected_and_have_both_junction_kinds() {
        let a = Town::generate(TownConfig { seed: 3, ..Default::default() });
        let b = Town::generate(TownConfig { seed: 3, ..Default::default() });
        assert_eq!(a.nodes, b.nodes);
        assert_eq!(a.links, b.links);
        assert_eq!(a.boxes, b.boxes);
        let keep = vec![true; a.links.len()];
        assert!(connected(a.nodes.len(), &a.links, &keep));
        let degrees: Vec<usize> = (0..a.nodes.len()).map(|n| a.degree(n)).collect();
        assert!(degrees.iter().all(|&d| d >= 2));
        let across_seeds: Vec<Vec<usize>> = (0..6).map(|s| {
            let t = Town::generate(TownConfig { seed: s, ..Default::default() });
            (0..t.nodes.len()).map(|n| t.degree(n)).collect()
        }).collect();
        assert!(across_seeds.iter().flatten().any(|&d| d == 3) && across_seeds.iter().flatten().any(|&d| d == 4));
        // Nothing static stands on the carriageway.
        for bx in a.boxes.iter().filter(|b| b.class == Class::Building) {
            assert!(a.nearest_link([bx.center[0], bx.center[1]]).0 > a.road_half_width());
        }
        assert!(!a.lights.is_empty());
    }

    #[test]
    fn routes_follow_the_right_lane_with_30m_target_points() {
        let t = Town::generate(TownConfig { seed: 1, ..Default::default() });
        let j = t.random_route(7, 3);
        let dense = t.lane_route(&j);
        let on_lane_centre = dense.iter().filter(|p| (t.nearest_link(**p).0 - t.cfg.lane_width / 2.0).abs() < 0.05).count();
        assert!(on_lane_centre as f64 > 0.9 * dense.len() as f64, "{on_lane_centre} of {} on the lane centre", dense.len());
        assert!(dense.iter().all(|p| t.nearest_link(*p).0 < t.cfg.lane_width), "all on the carriageway");
        let tps = Town::target_points(&dense, 30.0);
        for w in tps.windows(2).take(tps.len().saturating_sub(2)) {
            let g = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            // 1 m steps, plus up to one lane-offset jump (≈ 2.5 m) where the route turns at a junction.
            assert!(g <= 33.0 && g > 15.0, "target point gap {g}");
        }
    }
}
