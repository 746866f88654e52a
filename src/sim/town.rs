//! Procedural towns (seeded): a jittered grid road graph with some links removed (so both 3- and 4-way junctions
//! occur), curved two-way roads with one lane per direction plus a parking strip, sidewalks, buildings on the
//! blocks, parked cars at the curb, traffic-light poles at most junctions and all-way stop signs at some 3-way ones.
//! Routes are target points about 30 m apart.
//!
//! A road's centre line bends sideways by `bend · sin⁴(π t)` along its chord: the bend is zero with zero slope and
//! curvature at both ends, so junction geometry (stop lines, light poles, turns) stays that of the straight chord.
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
    /// Largest sideways bend of a road's centre line (m); each road draws its bend from ±this.
    pub max_bend: f64,
    /// Share of 3-way junctions controlled by all-way stop signs instead of lights.
    pub stop_sign_share: f64,
    /// The fewest junction-to-junction hops of a random route in this town (`random_route`).
    pub route_min_hops: usize,
    pub seed: u64,
}

impl TownConfig {
    /// Town seeds from here on are the long evaluation set's larger towns.
    pub const LONG_TOWNS: std::ops::Range<u64> = 300..400;

    /// The town of an evaluation route: the standard 4 × 4 grid, or for seeds in [`Self::LONG_TOWNS`] a 7 × 7 grid
    /// (four times the area) whose routes cross at least 12 junctions, 1–2 km like Longest6's.
    pub fn evaluation(seed: u64) -> Self {
        if Self::LONG_TOWNS.contains(&seed) {
            Self { nx: 7, ny: 7, route_min_hops: 12, seed, ..Default::default() }
        } else {
            Self { seed, ..Default::default() }
        }
    }

    /// Road-grid cells, the unit traffic is scaled by (9 for the standard town).
    pub fn cells(&self) -> usize {
        self.nx.saturating_sub(1) * self.ny.saturating_sub(1)
    }
}

impl Default for TownConfig {
    fn default() -> Self {
        Self { nx: 4, ny: 4, spacing: 90.0, jitter: 12.0, drop_link: 0.25, lane_width: 3.5, parking_width: 2.5, sidewalk_width: 2.5, parked_per_100m: 3.0, max_bend: 8.0, stop_sign_share: 0.5, route_min_hops: 3, seed: 0 }
    }
}

/// What covers the ground (`Town::ground_class`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ground {
    Grass,
    Road,
    Sidewalk,
    /// The solid line between a lane and its parking strip.
    LaneEdge,
    /// The dashed centre line.
    CentreDash,
}

/// What controls an approach into a junction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum JunctionControl {
    Light,
    Stop,
    None,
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
    /// Stop signs, one per approach of an all-way-stop junction: (junction node, position, approach link).
    pub stop_signs: Vec<(usize, [f64; 2], usize)>,
    /// Centre line of each link from `links[k].0` to `links[k].1`, vertices about 2 m apart.
    pub roads: Vec<Polyline>,
    paint_index: Arc<SegmentGrid>,
}

/// Distance from `p` to the segment a → b, and the distance along it of the closest point.
pub fn seg_dist(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> (f64, f64) {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = (dx * dx + dy * dy).max(1e-12);
    let t = (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0);
    let (qx, qy) = (a[0] + t * dx, a[1] + t * dy);
    (((p[0] - qx).powi(2) + (p[1] - qy).powi(2)).sqrt(), t * l2.sqrt())
}

/// Arc length at each vertex of a polyline (`[0]` = 0).
pub fn arc_lengths(pts: &[[f64; 2]]) -> Vec<f64> {
    let mut arc = Vec::with_capacity(pts.len().max(1));
    arc.push(0.0);
    for w in pts.windows(2) {
        arc.push(arc.last().unwrap() + (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]));
    }
    arc
}

/// A polyline with its cumulative arc length.
#[derive(Debug, Clone, PartialEq)]
pub struct Polyline {
    pub pts: Vec<[f64; 2]>,
    /// Arc length at each vertex (`arc[0] = 0`).
    pub arc: Vec<f64>,
}

impl Polyline {
    pub fn new(pts: Vec<[f64; 2]>) -> Self {
        let arc = arc_lengths(&pts);
        Self { pts, arc }
    }

    pub fn len(&self) -> f64 {
        *self.arc.last().unwrap()
    }

    pub fn is_empty(&self) -> bool {
        self.pts.len() < 2
    }

    /// Distance from `p` to segment `i` and the arc position of the closest point.
    fn seg(&self, p: [f64; 2], i: usize) -> (f64, f64) {
        let (d, s) = seg_dist(p, self.pts[i], self.pts[i + 1]);
        (d, self.arc[i] + s)
    }

    /// Distance to the line and the arc position of the closest point.
    pub fn nearest(&self, p: [f64; 2]) -> (f64, f64) {
        (0..self.pts.len() - 1).map(|i| self.seg(p, i)).min_by(|a, b| a.0.total_cmp(&b.0)).unwrap()
    }

    /// Point and unit direction at arc position `s` (clamped to the line).
    pub fn at(&self, s: f64) -> ([f64; 2], [f64; 2]) {
        let s = s.clamp(0.0, self.len());
        let i = self.arc.partition_point(|&a| a <= s).clamp(1, self.pts.len() - 1) - 1;
        let (a, b) = (self.pts[i], self.pts[i + 1]);
        let l = (self.arc[i + 1] - self.arc[i]).max(1e-12);
        let f = (s - self.arc[i]) / l;
        ([a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f], [(b[0] - a[0]) / l, (b[1] - a[1]) / l])
    }

    pub fn reversed(&self) -> Self {
        Self::new(self.pts.iter().rev().copied().collect())
    }

    /// Points every `step` metres from arc `s0` to `s1` (exclusive of `s1`), shifted `right` metres to the right
    /// of the direction of travel.
    pub fn sample_offset(&self, s0: f64, s1: f64, step: f64, right: f64) -> Vec<[f64; 2]> {
        let k = ((s1 - s0) / step).ceil().max(1.0) as usize;
        (0..k)
            .map(|i| {
                let (p, d) = self.at(s0 + (s1 - s0) * i as f64 / k as f64);
                [p[0] + d[1] * right, p[1] - d[0] * right]
            })
            .collect()
    }
}

/// A uniform grid over the town listing the road segments near each cell, so that the ground paint (evaluated for
/// every camera ray that hits the ground) looks at a handful of segments instead of all of them.
#[derive(Debug)]
struct SegmentGrid {
    origin: [f64; 2],
    cell: f64,
    nx: usize,
    ny: usize,
    /// (link, segment) per cell.
    cells: Vec<Vec<(u32, u32)>>,
    /// Largest distance the grid answers for (beyond it everything is off-road).
    reach: f64,
}

impl SegmentGrid {
    fn new(roads: &[Polyline], reach: f64) -> Self {
        let cell = 2.0;
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for p in roads.iter().flat_map(|r| &r.pts) {
            (x0, y0, x1, y1) = (x0.min(p[0]), y0.min(p[1]), x1.max(p[0]), y1.max(p[1]));
        }
        let origin = [x0 - reach - cell, y0 - reach - cell];
        let nx = ((x1 - origin[0] + reach + cell) / cell).ceil() as usize + 1;
        let ny = ((y1 - origin[1] + reach + cell) / cell).ceil() as usize + 1;
        let mut cells = vec![vec![]; nx * ny];
        for (k, r) in roads.iter().enumerate() {
            for i in 0..r.pts.len() - 1 {
                let (a, b) = (r.pts[i], r.pts[i + 1]);
                let cx0 = ((a[0].min(b[0]) - reach - origin[0]) / cell).floor().max(0.0) as usize;
                let cx1 = (((a[0].max(b[0]) + reach - origin[0]) / cell).floor() as usize).min(nx - 1);
                let cy0 = ((a[1].min(b[1]) - reach - origin[1]) / cell).floor().max(0.0) as usize;
                let cy1 = (((a[1].max(b[1]) + reach - origin[1]) / cell).floor() as usize).min(ny - 1);
                for cy in cy0..=cy1 {
                    for cx in cx0..=cx1 {
                        // Skip cells whose every point is farther than `reach` from the segment.
                        let c = [origin[0] + (cx as f64 + 0.5) * cell, origin[1] + (cy as f64 + 0.5) * cell];
                        if seg_dist(c, a, b).0 > reach + cell * std::f64::consts::FRAC_1_SQRT_2 {
                            continue;
                        }
                        cells[cy * nx + cx].push((k as u32, i as u32));
                    }
                }
            }
        }
        Self { origin, cell, nx, ny, cells, reach }
    }

    /// (distance, link, arc position) of the nearest road within `reach`.
    fn nearest(&self, roads: &[Polyline], p: [f64; 2]) -> Option<(f64, usize, f64)> {
        let cx = (p[0] - self.origin[0]) / self.cell;
        let cy = (p[1] - self.origin[1]) / self.cell;
        // For non-negative values the cast is the floor (and no libm call: this runs for every ground pixel).
        if cx < 0.0 || cy < 0.0 || cx as usize >= self.nx || cy as usize >= self.ny {
            return None;
        }
        // Squared distances in the loop (this runs for every ground pixel); one sqrt for the winner.
        let mut best: Option<(f64, u32, u32, f64)> = None;
        let reach2 = self.reach * self.reach;
        for &(k, i) in &self.cells[cy as usize * self.nx + cx as usize] {
            let r = &roads[k as usize];
            let (a, b) = (r.pts[i as usize], r.pts[i as usize + 1]);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let l2 = (dx * dx + dy * dy).max(1e-12);
            let t = (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0);
            let (ex, ey) = (p[0] - a[0] - t * dx, p[1] - a[1] - t * dy);
            let d2 = ex * ex + ey * ey;
            if d2 <= reach2 && best.is_none_or(|h| d2 < h.0) {
                best = Some((d2, k, i, t));
            }
        }
        best.map(|(d2, k, i, t)| {
            let r = &roads[k as usize];
            let l = r.arc[i as usize + 1] - r.arc[i as usize];
            (d2.sqrt(), k as usize, r.arc[i as usize] + t * l)
        })
    }
}

/// Centre line of a road from `a` to `b` bent sideways by `bend · sin⁴(π t)`, vertices about 2 m apart.
fn bent_road(a: [f64; 2], b: [f64; 2], bend: f64) -> Polyline {
    let len = (b[0] - a[0]).hypot(b[1] - a[1]);
    let left = [-(b[1] - a[1]) / len, (b[0] - a[0]) / len];
    let k = (len / 2.0).ceil().max(1.0) as usize;
    Polyline::new(
        (0..=k)
            .map(|i| {
                let t = i as f64 / k as f64;
                let o = bend * (std::f64::consts::PI * t).sin().powi(4);
                [a[0] + (b[0] - a[0]) * t + left[0] * o, a[1] + (b[1] - a[1]) * t + left[1] * o]
            })
            .collect(),
    )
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
        // About half the roads are bent; a bend is never so large that the road leaves its block.
        let bends: Vec<f64> = links.iter().map(|_| if rng.gen_bool(0.5) { rng.gen_range(-cfg.max_bend..=cfg.max_bend) } else { 0.0 }).collect();
        let mut town = Self::from_graph(cfg, nodes, links, &bends);
        town.furnish(&mut rng);
        town
    }

    /// A bare town (no furniture) on a given road graph; `bends` per link (m, positive to the left of a → b).
    pub fn from_graph(cfg: TownConfig, nodes: Vec<[f64; 2]>, links: Vec<(usize, usize)>, bends: &[f64]) -> Self {
        let roads: Vec<Polyline> = links.iter().zip(bends).map(|(&(a, b), &bend)| bent_road(nodes[a], nodes[b], bend)).collect();
        let reach = cfg.lane_width + cfg.parking_width + cfg.sidewalk_width + 0.5;
        let paint_index = Arc::new(SegmentGrid::new(&roads, reach));
        Self { cfg, nodes, links, boxes: vec![], lights: vec![], stop_signs: vec![], roads, paint_index }
    }

    /// Link `k`'s centre line in the direction of travel away from junction `from`.
    pub fn road_from(&self, k: usize, from: usize) -> Polyline {
        if self.links[k].0 == from {
            self.roads[k].clone()
        } else {
            self.roads[k].reversed()
        }
    }

    pub fn link_between(&self, a: usize, b: usize) -> Option<usize> {
        self.links.iter().position(|&(x, y)| (x == a && y == b) || (x == b && y == a))
    }

    /// Junctions with traffic lights or stop signs: (node, approach link) → which.
    pub fn control(&self, node: usize, link: usize) -> JunctionControl {
        if self.lights.iter().any(|&(n, _, k)| n == node && k == link) {
            JunctionControl::Light
        } else if self.stop_signs.iter().any(|&(n, _, k)| n == node && k == link) {
            JunctionControl::Stop
        } else {
            JunctionControl::None
        }
    }

    /// Nearest road link to a point: (distance to its centre line, link index, arc position along it).
    pub fn nearest_link(&self, p: [f64; 2]) -> (f64, usize, f64) {
        self.roads
            .iter()
            .enumerate()
            .map(|(k, r)| {
                let (d, s) = r.nearest(p);
                (d, k, s)
            })
            .min_by(|x, y| x.0.total_cmp(&y.0))
            .unwrap()
    }

    pub fn degree(&self, n: usize) -> usize {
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
            let len = self.roads[k].len();
            let n_cars = (len / 100.0 * self.cfg.parked_per_100m).round() as usize;
            for _ in 0..n_cars {
                let s = rng.gen_range(20.0..(len - 20.0).max(21.0));
                let (p, dir) = self.roads[k].at(s);
                let yaw = dir[1].atan2(dir[0]);
                let side = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
                let off = side * (self.cfg.lane_width + self.cfg.parking_width / 2.0);
                let c = [p[0] - dir[1] * off, p[1] + dir[0] * off];
                let color = [[200, 40, 40], [40, 60, 200], [220, 220, 220], [30, 30, 30], [60, 160, 60]][rng.gen_range(0..5)];
                self.boxes.push(Box3 { center: [c[0], c[1], 0.75], half: [2.2, 0.95, 0.75], yaw, color, class: Class::Vehicle });
            }
        }
        // Traffic lights (or, at some 3-way junctions, all-way stop signs): one per approach at junctions of degree
        // ≥ 3, on the approach's right curb.
        for n in 0..self.nodes.len() {
            if self.degree(n) < 3 {
                continue;
            }
            let stop = self.degree(n) == 3 && rng.gen_bool(self.cfg.stop_sign_share);
            for (k, &(a, b)) in self.links.iter().enumerate() {
                if a != n && b != n {
                    continue;
                }
                let (p, yaw) = self.approach_point(n, k, hw + 3.0, hw + 0.8);
                if stop {
                    // A 2.2 m post with a red sign plate facing the approach.
                    self.boxes.push(Box3 { center: [p[0], p[1], 1.1], half: [0.05, 0.05, 1.1], yaw: 0.0, color: [150, 150, 150], class: Class::Pole });
                    self.boxes.push(Box3 { center: [p[0], p[1], 2.5], half: [0.04, 0.38, 0.38], yaw, color: [210, 20, 20], class: Class::Pole });
                    self.stop_signs.push((n, p, k));
                } else {
                    self.boxes.push(Box3 { center: [p[0], p[1], 2.5], half: [0.15, 0.15, 2.5], yaw: 0.0, color: [60, 60, 60], class: Class::Pole });
                    self.lights.push((n, p, k));
                }
            }
        }
    }

    /// The head of traffic light `i` (`lights[i]`), which shows `lamp` (the colour of its current state): a dark
    /// housing over the approach lane on the far side of the junction, 4.4–5.6 m up, with the lamp face towards the
    /// approaching car. From the stop line it is ~19 m ahead and ~9° above the camera's axis, inside the 110° × 39°
    /// view (the pole on the near curb is beside a car waiting at the line and out of view). Overhead, so it is not
    /// a collision obstacle: these boxes are for the sensors only (`World::scene`), not in `boxes`.
    pub fn light_head(&self, i: usize, lamp: [u8; 3]) -> [Box3; 2] {
        let (n, _, k) = self.lights[i];
        let hw = self.road_half_width();
        let (p, yaw) = self.approach_point(n, k, -(hw + 0.5), self.cfg.lane_width / 2.0);
        let (c, s) = (yaw.cos(), yaw.sin());
        let housing = Box3 { center: [p[0], p[1], 5.0], half: [0.25, 0.5, 0.6], yaw, color: [35, 35, 35], class: Class::Pole };
        // The lamp: a plate on the housing's approach-facing side, standing out by 2 cm only, so cross traffic sees
        // the housing and not the other approach's colour.
        let front = [p[0] - c * 0.255, p[1] - s * 0.255];
        let lamp = Box3 { center: [front[0], front[1], 5.0], half: [0.015, 0.4, 0.4], yaw, color: lamp, class: Class::TrafficLight };
        [housing, lamp]
    }

    /// A point on the approach into junction `n` along link `k`, `back` m before the node and `right` m to the right
    /// of the travel direction (on the chord: roads are straight near their junctions), with the travel heading.
    pub fn approach_point(&self, n: usize, k: usize, back: f64, right: f64) -> ([f64; 2], f64) {
        let (a, b) = self.links[k];
        let other = if a == n { b } else { a };
        let (pn, po) = (self.nodes[n], self.nodes[other]);
        let len = (pn[0] - po[0]).hypot(pn[1] - po[1]);
        let dir = [(pn[0] - po[0]) / len, (pn[1] - po[1]) / len]; // travel direction into the junction
        let r = [dir[1], -dir[0]];
        ([pn[0] - dir[0] * back + r[0] * right, pn[1] - dir[1] * back + r[1] * right], dir[1].atan2(dir[0]))
    }

    /// What covers the ground at (x, y): the one classification behind both the camera's paint and the BEV
    /// semantic labels. `widen` (m) thickens the markings (the BEV labels' 0.25 m pixels would miss a 0.16 m line).
    pub fn ground_class(&self, widen: f64) -> Arc<dyn Fn(f64, f64) -> Ground + Send + Sync> {
        let roads = Arc::new(self.roads.clone());
        let grid = self.paint_index.clone();
        let (lw, hw, sw) = (self.cfg.lane_width, self.road_half_width(), self.cfg.sidewalk_width);
        Arc::new(move |x, y| {
            let Some((d, k, s)) = grid.nearest(&roads, [x, y]) else { return Ground::Grass };
            let len = roads[k].len();
            let near_end = s < hw + 2.0 || s > len - hw - 2.0; // inside or next to a junction: no markings
            if d < hw {
                if !near_end && d < 0.12 + widen && (s / 3.0).floor() as i64 % 2 == 0 {
                    Ground::CentreDash
                } else if !near_end && (d - lw).abs() < 0.08 + widen {
                    Ground::LaneEdge
                } else {
                    Ground::Road
                }
            } else if d < hw + sw {
                Ground::Sidewalk
            } else {
                Ground::Grass
            }
        })
    }

    /// Ground paint: asphalt (the parking strips too), a dashed centre line, solid lane edges, sidewalks, grass.
    pub fn ground_paint(&self) -> Arc<dyn Fn(f64, f64) -> [u8; 3] + Send + Sync> {
        let class = self.ground_class(0.0);
        Arc::new(move |x, y| match class(x, y) {
            Ground::CentreDash => [235, 235, 235],
            Ground::LaneEdge => [220, 220, 220],
            Ground::Road => [70, 70, 74],
            Ground::Sidewalk => [165, 160, 150],
            Ground::Grass => [80, 130, 60],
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
    /// Inside junctions the lane ends are joined by quadratic Bézier turns whose control point is where the two
    /// lane tangents cross, so the path is smooth enough to follow.
    pub fn lane_route(&self, junctions: &[usize]) -> Vec<[f64; 2]> {
        let off = self.cfg.lane_width / 2.0;
        let trim = self.road_half_width() + 2.0;
        let n = junctions.len().saturating_sub(1);
        // Per link: its lane points (trimmed inside interior junctions) and the end directions.
        let lanes: Vec<(Vec<[f64; 2]>, [f64; 2], [f64; 2])> = (0..n)
            .map(|i| {
                let k = self.link_between(junctions[i], junctions[i + 1]).expect("consecutive route junctions are linked");
                let road = self.road_from(k, junctions[i]);
                let t0 = if i == 0 { 0.0 } else { trim };
                let t1 = road.len() - if i + 1 == n { 0.0 } else { trim };
                let mut pts = road.sample_offset(t0, t1, 1.0, off);
                let (p1, d1) = road.at(t1);
                pts.push([p1[0] + d1[1] * off, p1[1] - d1[0] * off]);
                (pts, road.at(t0).1, d1)
            })
            .collect();
        let mut pts: Vec<[f64; 2]> = vec![];
        for i in 0..n {
            let (lane, _, d0) = &lanes[i];
            pts.extend_from_slice(&lane[..lane.len() - 1]);
            let e0 = *lane.last().unwrap();
            if i + 1 < n {
                let (next, d1, _) = &lanes[i + 1];
                let s1 = next[0];
                // Control point: intersection of the two lane tangents (midpoint when they are nearly parallel).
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
            } else {
                pts.push(e0);
            }
        }
        pts
    }

    /// Target points about `spacing` m apart along a dense route (the first is the route start).
    pub fn target_points(dense: &[[f64; 2]], spacing: f64) -> Vec<[f64; 2]> {
        Self::target_points_keeping(dense, spacing, &[])
    }

    /// Target points about `spacing` m apart along a dense route, plus the dense points at the (sorted) indices
    /// `keep`, where the count restarts: the leaderboard's `downsample_route`, which keeps every point where the road
    /// option changes (a junction's entry and exit) and the points at most 50 m apart between them.
    pub fn target_points_keeping(dense: &[[f64; 2]], spacing: f64, keep: &[usize]) -> Vec<[f64; 2]> {
        Self::target_indices_keeping(dense, spacing, keep).into_iter().map(|i| dense[i]).collect()
    }

    /// The dense-route indices of [`Town::target_points_keeping`]'s points.
    pub fn target_indices_keeping(dense: &[[f64; 2]], spacing: f64, keep: &[usize]) -> Vec<usize> {
        let mut out = vec![0];
        let mut acc = 0.0;
        let mut keep = keep.iter().copied().peekable();
        for (i, w) in dense.windows(2).enumerate() {
            acc += (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            let mut kept = false;
            while keep.peek().is_some_and(|&k| k <= i + 1) {
                kept |= keep.next() == Some(i + 1);
            }
            if acc >= spacing || kept {
                out.push(i + 1);
                acc = 0.0;
            }
        }
        if dense[*out.last().unwrap()] != dense[dense.len() - 1] {
            out.push(dense.len() - 1);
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
        // Curved roads: some centre lines leave their chord by metres in the middle, yet meet the junctions
        // head-on (the bend has zero slope at the ends).
        let towns: Vec<Town> = (0..6).map(|s| Town::generate(TownConfig { seed: s, ..Default::default() })).collect();
        let bent = towns.iter().flat_map(|t| t.links.iter().zip(&t.roads).map(move |(&(p, q), r)| {
            let mid = r.at(r.len() / 2.0).0;
            (seg_dist(mid, t.nodes[p], t.nodes[q]).0, r, t.nodes[p], t.nodes[q])
        })).filter(|(d, ..)| *d > 2.0).collect::<Vec<_>>();
        assert!(bent.len() > 10, "{} bent roads", bent.len());
        for (_, r, p, q) in &bent {
            let chord = [(q[0] - p[0]) / r.len(), (q[1] - p[1]) / r.len()];
            let (_, d) = r.at(0.5);
            let cos = (d[0] * chord[0] + d[1] * chord[1]) / chord[0].hypot(chord[1]);
            assert!(cos > 0.999, "tangent at the junction along the chord ({cos})");
        }
        // All-way stops at some 3-way junctions, lights elsewhere; never both at one junction.
        assert!(towns.iter().any(|t| !t.stop_signs.is_empty()));
        for t in &towns {
            for &(n, _, _) in &t.stop_signs {
                assert_eq!(t.degree(n), 3);
                assert!(!t.lights.iter().any(|l| l.0 == n));
            }
        }
    }

    #[test]
    fn ground_paint_index_agrees_with_brute_force() {
        let t = Town::generate(TownConfig { seed: 2, ..Default::default() });
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let reach = t.road_half_width() + t.cfg.sidewalk_width + 0.5;
        for _ in 0..3000 {
            let p = [rng.gen_range(-40.0..310.0), rng.gen_range(-40.0..310.0)];
            let brute = t.nearest_link(p);
            match t.paint_index.nearest(&t.roads, p) {
                Some((d, _, _)) => assert!((d - brute.0).abs() < 1e-9, "{p:?}: {d} vs {}", brute.0),
                None => assert!(brute.0 > reach, "{p:?}: the grid missed a road {} m away", brute.0),
            }
        }
    }

    #[test]
    fn kept_points_restart_the_target_spacing() {
        let line: Vec<[f64; 2]> = (0..100).map(|i| [i as f64, 0.0]).collect();
        let xs = |tps: Vec<[f64; 2]>| tps.iter().map(|p| p[0]).collect::<Vec<_>>();
        assert_eq!(xs(Town::target_points(&line, 30.0)), [0.0, 30.0, 60.0, 90.0, 99.0]);
        // Entry 45 and exit 50 (as a junction's), then 30 m on from the exit; 0 and the last are there anyway.
        assert_eq!(xs(Town::target_points_keeping(&line, 30.0, &[0, 45, 50, 99])), [0.0, 30.0, 45.0, 50.0, 80.0, 99.0]);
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
