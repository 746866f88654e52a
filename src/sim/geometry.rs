//! World geometry for the simulator: yaw-oriented boxes on a ground plane, and ray casting against them.
//!
//! The world frame is REP-103-like (x east, y north, z up, yaw counter-clockwise); ego-frame sensor data is
//! produced in REP-103 `base_link` and only converted to the CARLA frame by `preprocess`, like real data.
use nalgebra::{Point3, Vector3};

/// What a surface is, for colours, LiDAR intensity and (later) labels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Class {
    Vehicle,
    Pedestrian,
    Building,
    Pole,
    TrafficLight,
}

/// A box of half extents `half`, centred at `center`, rotated by `yaw` about z.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Box3 {
    pub center: [f64; 3],
    pub half: [f64; 3],
    pub yaw: f64,
    pub color: [u8; 3],
    pub class: Class,
}

/// A ray hit: distance along the (unit) ray, surface normal (world), and what was hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    pub t: f64,
    pub normal: Vector3<f64>,
    pub color: [u8; 3],
    /// `None` for the ground.
    pub object: Option<usize>,
}

/// Ground appearance at a world (x, y): road, lane marking, sidewalk, grass.
pub type GroundPaint = dyn Fn(f64, f64) -> [u8; 3] + Send + Sync;

pub struct Scene {
    pub boxes: Vec<Box3>,
    pub ground: Box<GroundPaint>,
    grid: Option<Grid>,
    /// (sin, cos) of each box's yaw, filled by `build_index` (a sincos per ray-box test was 10 % of a frame).
    trig: Vec<(f64, f64)>,
    /// Highest box top (m): a rising ray above it hits nothing, so sky rays stop there instead of at `max`.
    top: f64,
}

/// A uniform 2-D grid over the boxes' footprints, walked cell by cell along a ray (2-D DDA), so a ray tests only
/// the boxes near its path instead of all of them.
struct Grid {
    x0: f64,
    y0: f64,
    cell: f64,
    nx: usize,
    ny: usize,
    cells: Vec<Vec<u32>>,
}

impl Grid {
    fn build(boxes: &[Box3], cell: f64) -> Option<Self> {
        if boxes.is_empty() {
            return None;
        }
        let r = |b: &Box3| b.half[0].hypot(b.half[1]);
        let x0 = boxes.iter().map(|b| b.center[0] - r(b)).fold(f64::MAX, f64::min) - cell;
        let y0 = boxes.iter().map(|b| b.center[1] - r(b)).fold(f64::MAX, f64::min) - cell;
        let x1 = boxes.iter().map(|b| b.center[0] + r(b)).fold(f64::MIN, f64::max) + cell;
        let y1 = boxes.iter().map(|b| b.center[1] + r(b)).fold(f64::MIN, f64::max) + cell;
        let (nx, ny) = (((x1 - x0) / cell).ceil() as usize, ((y1 - y0) / cell).ceil() as usize);
        let mut cells = vec![Vec::new(); nx * ny];
        for (i, b) in boxes.iter().enumerate() {
            let rr = r(b);
            let (ia, ib) = (((b.center[0] - rr - x0) / cell) as usize, ((b.center[0] + rr - x0) / cell) as usize);
            let (ja, jb) = (((b.center[1] - rr - y0) / cell) as usize, ((b.center[1] + rr - y0) / cell) as usize);
            for j in ja..=jb.min(ny - 1) {
                for ii in ia..=ib.min(nx - 1) {
                    cells[j * nx + ii].push(i as u32);
                }
            }
        }
        Some(Self { x0, y0, cell, nx, ny, cells })
    }
}

impl Scene {
    pub fn new(ground: Box<GroundPaint>) -> Self {
        Self { boxes: Vec::new(), ground, grid: None, trig: Vec::new(), top: f64::INFINITY }
    }

    /// Index the boxes for fast ray casting; call after the boxes are final (and again if they change).
    pub fn build_index(&mut self) {
        self.grid = Grid::build(&self.boxes, 8.0);
        self.trig = self.boxes.iter().map(|b| b.yaw.sin_cos()).collect();
        self.top = self.boxes.iter().map(|b| b.center[2] + b.half[2]).fold(f64::NEG_INFINITY, f64::max);
    }

    /// Nearest hit of the ray `o + t·d` (d unit length) with t in (0, max].
    pub fn raycast(&self, o: &Point3<f64>, d: &Vector3<f64>, max: f64) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let max = if d.z > 1e-9 { max.min(((self.top - o.z) / d.z).max(0.0)) } else { max };
        // The ground hit bounds the box search; its paint is looked up only if no box is in front of it.
        if d.z < -1e-9 {
            let t = -o.z / d.z;
            if t > 0.0 && t <= max {
                best = Some(Hit { t, normal: Vector3::z(), color: [0; 3], object: None });
            }
        }
        let best = self.nearest_box(o, d, max, best);
        best.map(|h| match h.object {
            Some(_) => h,
            None => {
                let p = o + d * h.t;
                Hit { color: (self.ground)(p.x, p.y), ..h }
            }
        })
    }

    /// Nearest box hit closer than `ground` (the ground hit, if any) and `max`. Among boxes hit at exactly the same
    /// distance (coincident faces) the one tested last wins, where a box spanning several grid cells is tested
    /// again in each: the images depend on that order, and the mailbox below keeps it.
    fn nearest_box(&self, o: &Point3<f64>, d: &Vector3<f64>, max: f64, ground: Option<Hit>) -> Option<Hit> {
        let mut best = ground;
        let Some(g) = &self.grid else {
            for i in 0..self.boxes.len() {
                self.test_box(i, o, d, max, &mut best);
            }
            return best;
        };
        // The mailbox remembers each box's entry distance for this ray, so that a box met again in the next cell is
        // not tested again: the re-test can only win (again) on a tie with the current best, and then it does.
        MAILBOX.with_borrow_mut(|(ray, seen)| {
            *ray = ray.wrapping_add(1);
            if *ray == 0 || seen.len() < self.boxes.len() {
                seen.clear();
                seen.resize(self.boxes.len(), (0, f64::INFINITY));
                *ray = 1;
            }
            self.walk_grid(g, o, d, max, &mut best, |i, best| {
                let (stamp, t) = seen[i];
                if stamp != *ray {
                    seen[i] = (*ray, self.test_box(i, o, d, max, best));
                } else if t <= best.map_or(max, |h| h.t) && best.is_some_and(|h| h.object != Some(i)) {
                    self.test_box(i, o, d, max, best); // a tie with another box: this one was tested last
                }
            });
        });
        best
    }

    /// Test box `i` against the ray and keep the hit if it is not farther than `best` (and `max`). Returns the
    /// entry distance (∞ for a miss) whether or not it was kept.
    #[inline]
    fn test_box(&self, i: usize, o: &Point3<f64>, d: &Vector3<f64>, max: f64, best: &mut Option<Hit>) -> f64 {
        let lim = best.map_or(max, |h| h.t);
        let b = &self.boxes[i];
        // Cheap exact rejection first: the ray's line passes the box's footprint circle (with slack for rounding).
        let (rx, ry) = (o.x - b.center[0], o.y - b.center[1]);
        let cross = rx * d.y - ry * d.x;
        let r2 = b.half[0] * b.half[0] + b.half[1] * b.half[1];
        if cross * cross > r2 * (d.x * d.x + d.y * d.y) * (1.0 + 1e-9) + 1e-12 {
            return f64::INFINITY;
        }
        let sc = self.trig.get(i).copied().filter(|_| self.trig.len() == self.boxes.len()).unwrap_or_else(|| b.yaw.sin_cos());
        match ray_box_sc(o, d, b, sc, f64::INFINITY) {
            Some((t, n)) => {
                if t <= lim {
                    *best = Some(Hit { t, normal: n, color: self.boxes[i].color, object: Some(i) });
                }
                t
            }
            None => f64::INFINITY,
        }
    }

    /// 2-D DDA over the grid, in units of the 3-D ray parameter t, handing `visit` the boxes of each cell the ray
    /// crosses until a hit is nearer than the next cell.
    fn walk_grid(&self, g: &Grid, o: &Point3<f64>, d: &Vector3<f64>, max: f64, best: &mut Option<Hit>, mut visit: impl FnMut(usize, &mut Option<Hit>)) {
        let lim = best.map_or(max, |h| h.t);
        let (fx, fy) = ((o.x - g.x0) / g.cell, (o.y - g.y0) / g.cell);
        // Floor by truncation and a correction: exact, and without the libm call `f64::floor` is on baseline x86-64.
        let floor = |x: f64| (x as i64) - i64::from(((x as i64) as f64) > x);
        let (mut ci, mut cj) = (floor(fx), floor(fy));
        let step = |dv: f64| if dv > 0.0 { 1i64 } else { -1 };
        let (si, sj) = (step(d.x), step(d.y));
        let inf = f64::INFINITY;
        let next = |f: f64, c: i64, s: i64, dv: f64| if dv.abs() < 1e-12 { inf } else { ((c + i64::from(s > 0)) as f64 - f) * g.cell / dv };
        let (mut tx, mut ty) = (next(fx, ci, si, d.x), next(fy, cj, sj, d.y));
        let (dtx, dty) = (if d.x.abs() < 1e-12 { inf } else { g.cell / d.x.abs() }, if d.y.abs() < 1e-12 { inf } else { g.cell / d.y.abs() });
        let mut t_enter = 0.0;
        while t_enter <= lim.min(best.map_or(max, |h| h.t)) {
            let inside = ci >= 0 && cj >= 0 && (ci as usize) < g.nx && (cj as usize) < g.ny;
            if inside {
                for &i in &g.cells[cj as usize * g.nx + ci as usize] {
                    visit(i as usize, best);
                }
            } else if (ci < 0 && si < 0) || (cj < 0 && sj < 0) || (ci >= g.nx as i64 && si > 0) || (cj >= g.ny as i64 && sj > 0) {
                break; // outside and moving away
            }
            let t_exit = tx.min(ty);
            if best.is_some_and(|h| h.object.is_some() && h.t <= t_exit) || t_exit == inf {
                break;
            }
            t_enter = t_exit;
            if tx < ty {
                ci += si;
                tx += dtx;
            } else {
                cj += sj;
                ty += dty;
            }
        }
    }
}

thread_local! {
    /// Per thread: the current ray's number and, per box, the number of the last ray that tested it and the entry
    /// distance it found.
    static MAILBOX: std::cell::RefCell<(u32, Vec<(u32, f64)>)> = const { std::cell::RefCell::new((0, Vec::new())) };
}

/// Slab test in the box's frame. Returns the entry distance (≤ `max`) and the world normal of the entry face.
/// Slab test against an oriented box, with the box's (sin, cos) of yaw precomputed.
fn ray_box_sc(o: &Point3<f64>, d: &Vector3<f64>, b: &Box3, (s, c): (f64, f64), max: f64) -> Option<(f64, Vector3<f64>)> {
    // World → box frame: rotate by −yaw about z around the centre.
    let rel = [o.x - b.center[0], o.y - b.center[1], o.z - b.center[2]];
    let lo = [c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]];
    let ld = [c * d.x + s * d.y, -s * d.x + c * d.y, d.z];
    let (mut t0, mut t1, mut axis, mut sign) = (f64::NEG_INFINITY, f64::INFINITY, 0usize, 0.0);
    for k in 0..3 {
        if ld[k].abs() < 1e-12 {
            if lo[k].abs() > b.half[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / ld[k];
        let (mut a, mut bb) = ((-b.half[k] - lo[k]) * inv, (b.half[k] - lo[k]) * inv);
        let mut sg = -1.0;
        if a > bb {
            std::mem::swap(&mut a, &mut bb);
            sg = 1.0;
        }
        if a > t0 {
            t0 = a;
            axis = k;
            sign = sg;
        }
        t1 = t1.min(bb);
        if t0 > t1 {
            return None;
        }
    }
    if t0 <= 1e-9 || t0 > max {
        return None; // starting inside a box, or beyond range
    }
    let mut n_local = [0.0; 3];
    n_local[axis] = sign;
    let n = Vector3::new(c * n_local[0] - s * n_local[1], s * n_local[0] + c * n_local[1], n_local[2]);
    Some((t0, n))
}

/// Ego pose in the world: position of `base_link` on the ground and heading.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EgoPose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

impl EgoPose {
    /// base_link (REP-103) → world.
    pub fn to_world(&self, p: [f64; 3]) -> Point3<f64> {
        let (s, c) = self.yaw.sin_cos();
        Point3::new(self.x + c * p[0] - s * p[1], self.y + s * p[0] + c * p[1], p[2])
    }

    pub fn dir_to_world(&self, v: [f64; 3]) -> Vector3<f64> {
        let (s, c) = self.yaw.sin_cos();
        Vector3::new(c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])
    }

    /// world → base_link (REP-103).
    pub fn to_ego(&self, p: &Point3<f64>) -> [f64; 3] {
        let (s, c) = self.yaw.sin_cos();
        let (dx, dy) = (p.x - self.x, p.y - self.y);
        [c * dx + s * dy, -s * dx + c * dy, p.z]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_box(yaw: f64) -> Box3 {
        Box3 { center: [10.0, 0.0, 1.0], half: [1.0, 2.0, 1.0], yaw, color: [1, 2, 3], class: Class::Vehicle }
    }

    #[test]
    fn ray_hits_box_faces_and_ground() {
        let mut s = Scene::new(Box::new(|_, _| [9, 9, 9]));
        s.boxes.push(unit_box(0.0));
        let o = Point3::new(0.0, 0.0, 1.0);
        let h = s.raycast(&o, &Vector3::x(), 100.0).unwrap();
        assert!((h.t - 9.0).abs() < 1e-9 && h.normal == -Vector3::x() && h.object == Some(0));
        // Rotated 90°: the 2 m half extent now lies along x → face at x = 8.
        let mut s90 = Scene::new(Box::new(|_, _| [9, 9, 9]));
        s90.boxes.push(unit_box(std::f64::consts::FRAC_PI_2));
        s90.build_index();
        let h = s90.raycast(&o, &Vector3::x(), 100.0).unwrap();
        assert!((h.t - 8.0).abs() < 1e-9, "{}", h.t);
        // Looking down 45° to the side: ground at distance √2.
        let d = Vector3::new(0.0, 1.0, -1.0).normalize();
        let h = s.raycast(&o, &d, 100.0).unwrap();
        assert!((h.t - 2f64.sqrt()).abs() < 1e-9 && h.object.is_none() && h.color == [9, 9, 9]);
        assert!(s.raycast(&o, &Vector3::y(), 100.0).is_none());
        assert!(s.raycast(&o, &Vector3::x(), 5.0).is_none(), "beyond max range");
    }

    #[test]
    fn grid_index_finds_the_same_hits_as_brute_force() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut s = Scene::new(Box::new(|_, _| [1, 1, 1]));
        for _ in 0..200 {
            s.boxes.push(Box3 {
                center: [rng.gen_range(-100.0..100.0), rng.gen_range(-100.0..100.0), 1.0],
                half: [rng.gen_range(0.3..6.0), rng.gen_range(0.3..6.0), rng.gen_range(0.5..8.0)],
                yaw: rng.gen_range(-3.0..3.0),
                color: [0, 0, 0],
                class: Class::Building,
            });
        }
        let rays: Vec<(Point3<f64>, Vector3<f64>)> = (0..3000)
            .map(|_| (Point3::new(rng.gen_range(-120.0..120.0), rng.gen_range(-120.0..120.0), rng.gen_range(0.5..3.0)),
                      Vector3::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-0.3..0.2)).normalize()))
            .collect();
        let brute: Vec<Option<Hit>> = rays.iter().map(|(o, d)| s.raycast(o, d, 150.0)).collect();
        s.build_index();
        for ((o, d), b) in rays.iter().zip(&brute) {
            let g = s.raycast(o, d, 150.0);
            assert_eq!(g.map(|h| h.object), b.map(|h| h.object), "ray {o:?} {d:?}");
            if let (Some(g), Some(b)) = (g, b) {
                assert!((g.t - b.t).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn coincident_faces_resolve_as_without_the_index() {
        // A wide box spanning several grid cells and a small one whose front face is the same plane (x = 25): the ray
        // along +x hits both at exactly t = 25. Brute force keeps the one tested last (the higher index); the grid
        // walk meets the wide box first in an earlier cell and both again in the next, and must end the same way.
        let wide = Box3 { center: [30.0, 0.0, 1.0], half: [5.0, 20.0, 2.0], yaw: 0.0, color: [1, 1, 1], class: Class::Building };
        let small = Box3 { center: [26.0, 0.0, 1.0], half: [1.0, 1.0, 1.0], yaw: 0.0, color: [2, 2, 2], class: Class::Vehicle };
        let o = Point3::new(0.0, 0.0, 1.0);
        for boxes in [vec![small, wide], vec![wide, small]] {
            let mut s = Scene::new(Box::new(|_, _| [0, 0, 0]));
            s.boxes = boxes;
            let brute = s.raycast(&o, &Vector3::x(), 100.0).unwrap();
            assert_eq!((brute.t, brute.object), (25.0, Some(1)));
            s.build_index();
            let indexed = s.raycast(&o, &Vector3::x(), 100.0).unwrap();
            assert_eq!((indexed.t, indexed.object, indexed.color), (brute.t, brute.object, brute.color));
        }
    }

    #[test]
    fn ego_frame_roundtrip() {
        let e = EgoPose { x: 5.0, y: -2.0, yaw: 0.7 };
        let w = e.to_world([3.0, 1.0, 0.5]);
        let back = e.to_ego(&w);
        assert!((back[0] - 3.0).abs() < 1e-12 && (back[1] - 1.0).abs() < 1e-12);
    }
}
