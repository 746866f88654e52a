//! Fuzz targets for everything a peer can send: CDR bytes (with the 4-byte encapsulation header, as on the wire)
//! → the message struct, with the same deserializer ros2-client uses → the node's validation → preprocessing of
//! what validation accepts. One target each for Image, PointCloud2, Odometry, Path, PointStamped and Clock.
//!
//! [`Mutator`] is a structure-aware mutation fuzzer on stable Rust (not coverage-guided): it starts from valid
//! encodings of each message and flips bytes, rewrites 32-bit fields with boundary values (lengths, sizes,
//! offsets), truncates, extends and splices. `examples/fuzz_inputs.rs` runs it for a time budget and the test suite
//! runs a short smoke pass; a target that panics is a crash.
use super::msgs::*;
use super::params::NodeParams;
use super::state::Shared;
use crate::preprocess::{ImagePreprocessor, ImageView, LidarConfig, LidarPreprocessor};
use byteorder::{BigEndian, LittleEndian};
use rand::Rng;
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::sync::Mutex;

pub const TARGETS: [&str; 6] = ["image", "point_cloud", "odometry", "path", "point_stamped", "clock"];

/// Decode a wire payload: encapsulation header (CDR_BE 0x0000 or CDR_LE 0x0001), then the CDR body.
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, String> {
    let (head, body) = bytes.split_at_checked(4).ok_or("shorter than the encapsulation header")?;
    match (head[0], head[1]) {
        (0, 0) => rustdds::cdr_encoding::from_bytes::<T, BigEndian>(body).map(|r| r.0).map_err(|e| e.to_string()),
        (0, 1) => rustdds::cdr_encoding::from_bytes::<T, LittleEndian>(body).map(|r| r.0).map_err(|e| e.to_string()),
        _ => Err(format!("unsupported encapsulation {:02x}{:02x}", head[0], head[1])),
    }
}

/// A wire payload, little-endian CDR.
pub fn encode<T: Serialize>(v: &T) -> Vec<u8> {
    let mut out = vec![0, 1, 0, 0];
    out.extend(rustdds::cdr_encoding::to_vec::<T, LittleEndian>(v).expect("serialisable"));
    out
}

/// The node's receive path without DDS: its shared state, and the preprocessors inference would run.
pub struct Harness {
    pub shared: Shared,
    image: Mutex<ImagePreprocessor>,
    lidar: Mutex<LidarPreprocessor>,
}

/// What one input did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Undecodable,
    Refused,
    Accepted,
}

impl Default for Harness {
    fn default() -> Self {
        Self::new(&NodeParams::default())
    }
}

impl Harness {
    pub fn new(p: &NodeParams) -> Self {
        Self { shared: Shared::new(p), image: Mutex::default(), lidar: Mutex::new(LidarPreprocessor::new(LidarConfig::default())) }
    }

    fn malformed_total(&self) -> u64 {
        super::state::lock(&self.shared.stats).malformed.values().sum()
    }

    /// Feed one payload to target `name`.
    pub fn run(&self, name: &str, bytes: &[u8]) -> Outcome {
        let before = self.malformed_total();
        let decoded = match name {
            "image" => decode::<Image>(bytes).map(|m| self.image_msg(m)),
            "point_cloud" => decode::<PointCloud2>(bytes).map(|m| self.cloud_msg(m)),
            "odometry" => decode::<Odometry>(bytes).map(|m| self.shared.on_odometry(m)),
            "path" => decode::<Path>(bytes).map(|m| self.shared.on_route(m)),
            "point_stamped" => decode::<PointStamped>(bytes).map(|m| self.shared.on_target(m)),
            "clock" => decode::<Clock>(bytes).map(|m| self.shared.on_clock(m)),
            other => panic!("no fuzz target `{other}`"),
        };
        match decoded {
            Err(e) => {
                self.shared.undecodable(name, &e);
                Outcome::Undecodable
            }
            Ok(()) if self.malformed_total() > before => Outcome::Refused,
            Ok(()) => Outcome::Accepted,
        }
    }

    /// Validation, then the model-input conversion (crop, resize, normalise) the inference thread would run.
    fn image_msg(&self, m: Image) {
        if self.shared.check_camera(&m).is_ok() {
            let enc = m.encoding.parse().expect("validated");
            let view = ImageView { width: m.width, height: m.height, step: m.step, encoding: enc, data: &m.data };
            let _ = super::state::lock(&self.image).to_tensor(&view, [256, 1024]).expect("a validated image preprocesses");
        }
        self.shared.on_camera(m);
    }

    /// Validation, then the BEV histogram.
    fn cloud_msg(&self, m: PointCloud2) {
        if self.shared.check_lidar(&m).is_ok() {
            super::state::fields_view(&m, |view| {
                super::state::lock(&self.lidar).process(&view, None).map(|_| ()).expect("a validated cloud preprocesses");
            });
        }
        self.shared.on_lidar(m);
    }
}

fn header(frame: &str) -> Header {
    Header { stamp: Time { sec: 100, nanosec: 5 }, frame_id: frame.into() }
}

/// Valid payloads to start from, per target.
pub fn seeds(name: &str) -> Vec<Vec<u8>> {
    let xyz = |step: u32| ["x", "y", "z"].iter().enumerate().map(|(i, n)| PointField { name: n.to_string(), offset: 4 * i as u32, datatype: 7, count: 1 }).chain(std::iter::once(PointField { name: "intensity".into(), offset: 12, datatype: 7, count: 1 }).filter(move |_| step >= 16)).collect::<Vec<_>>();
    let cloud = |n: u32, step: u32| {
        let mut data = vec![0u8; (n * step) as usize];
        for (i, p) in data.chunks_exact_mut(step as usize).enumerate() {
            p[..4].copy_from_slice(&(i as f32 * 0.5 + 3.0).to_le_bytes());
            p[8..12].copy_from_slice(&(-1.5f32).to_le_bytes());
        }
        PointCloud2 { header: header("ego_vehicle/lidar"), height: 1, width: n, fields: xyz(step), is_bigendian: false, point_step: step, row_step: n * step, data, is_dense: true }
    };
    let pose = |x: f64| Pose { position: Point { x, y: 2.0, z: 0.0 }, orientation: Quaternion::from_yaw(0.3) };
    match name {
        "image" => vec![
            encode(&Image { header: header("ego_vehicle/rgb_front"), height: 4, width: 8, encoding: "bgra8".into(), is_bigendian: 0, step: 32, data: (0..128).map(|i| i as u8).collect() }),
            encode(&Image { header: header("ego_vehicle/rgb_front"), height: 3, width: 5, encoding: "rgb8".into(), is_bigendian: 0, step: 16, data: vec![7; 48] }),
            encode(&Image { header: header("ego_vehicle/rgb_front"), height: 2, width: 2, encoding: "mono8".into(), is_bigendian: 0, step: 2, data: vec![1, 2, 3, 4] }),
        ],
        "point_cloud" => vec![encode(&cloud(6, 16)), encode(&cloud(3, 12))],
        "odometry" => vec![encode(&Odometry {
            header: header("map"),
            child_frame_id: "base_link".into(),
            pose: PoseWithCovariance { pose: pose(1.0), covariance: [0.0; 36] },
            twist: TwistWithCovariance { twist: Twist { linear: Vector3 { x: 2.0, ..Default::default() }, ..Default::default() }, covariance: [0.0; 36] },
        })],
        "path" => vec![encode(&Path { header: header("map"), poses: (0..4).map(|i| PoseStamped { header: header("map"), pose: pose(i as f64 * 5.0) }).collect() })],
        "point_stamped" => vec![
            encode(&PointStamped { header: header("base_link"), point: Point { x: 20.0, y: 1.0, z: 0.0 } }),
            encode(&PointStamped { header: header("map"), point: Point { x: 20.0, y: 1.0, z: 0.0 } }),
        ],
        "clock" => vec![encode(&Clock { clock: Time { sec: 100, nanosec: 0 } }), encode(&Clock { clock: Time { sec: 101, nanosec: 999_999_999 } })],
        other => panic!("no fuzz target `{other}`"),
    }
}

/// Mutations of valid payloads.
pub struct Mutator {
    pub seeds: Vec<Vec<u8>>,
}

const INTERESTING: [u32; 12] = [0, 1, 2, 3, 4, 7, 8, 0x7f, 0xff, 0xffff, 0x7fff_ffff, 0xffff_ffff];

impl Mutator {
    pub fn next(&self, rng: &mut impl Rng) -> Vec<u8> {
        let mut b = self.seeds[rng.gen_range(0..self.seeds.len())].clone();
        for _ in 0..rng.gen_range(1..=4) {
            match rng.gen_range(0..7) {
                0 if !b.is_empty() => {
                    let i = rng.gen_range(0..b.len());
                    b[i] ^= 1 << rng.gen_range(0..8);
                }
                1 if b.len() >= 8 => {
                    // A 32-bit field (lengths, sizes, steps, offsets are all 4-aligned after the header).
                    let i = 4 + 4 * rng.gen_range(0..(b.len() - 4) / 4);
                    let v = if rng.gen_bool(0.7) { INTERESTING[rng.gen_range(0..INTERESTING.len())] } else { rng.gen() };
                    b[i..i + 4].copy_from_slice(&v.to_le_bytes());
                }
                2 if !b.is_empty() => b.truncate(rng.gen_range(0..b.len())),
                3 => b.extend((0..rng.gen_range(1..64)).map(|_| rng.gen::<u8>())),
                4 if !b.is_empty() => {
                    let i = rng.gen_range(0..b.len());
                    b[i] = rng.gen();
                }
                5 => {
                    // Splice the tail of another seed.
                    let o = &self.seeds[rng.gen_range(0..self.seeds.len())];
                    let (i, j) = (rng.gen_range(0..=b.len()), rng.gen_range(0..=o.len()));
                    b.truncate(i);
                    b.extend_from_slice(&o[j..]);
                }
                6 if b.len() >= 16 => {
                    // A 64-bit float field set to NaN, ±inf or a huge value.
                    let i = 4 + 4 * rng.gen_range(0..(b.len() - 12) / 4);
                    let v = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300, -0.0][rng.gen_range(0..5)];
                    b[i..i + 8].copy_from_slice(&v.to_le_bytes());
                }
                _ => {}
            }
        }
        b
    }
}

/// Counts of one fuzzing run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RunStats {
    pub execs: u64,
    pub crashes: u64,
    pub undecodable: u64,
    pub refused: u64,
    pub accepted: u64,
}

/// Run target `name` until `stop(execs)` says so; a panic is counted as a crash and the run goes on.
pub fn fuzz(name: &str, seed: u64, mut stop: impl FnMut(u64) -> bool) -> RunStats {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let m = Mutator { seeds: seeds(name) };
    let h = Harness::default();
    let mut s = RunStats::default();
    while !stop(s.execs) {
        let input = if s.execs < m.seeds.len() as u64 { m.seeds[s.execs as usize].clone() } else { m.next(&mut rng) };
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| h.run(name, &input))) {
            Ok(Outcome::Undecodable) => s.undecodable += 1,
            Ok(Outcome::Refused) => s.refused += 1,
            Ok(Outcome::Accepted) => s.accepted += 1,
            Err(_) => {
                s.crashes += 1;
                log::error!("fuzz target {name} crashed on {input:02x?}");
            }
        }
        s.execs += 1;
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_are_accepted_and_garbage_is_refused() {
        for t in TARGETS {
            let h = Harness::default();
            for s in seeds(t) {
                assert_eq!(h.run(t, &s), Outcome::Accepted, "{t} seed");
            }
            assert_eq!(h.run(t, &[0, 1, 0, 0, 1]), Outcome::Undecodable, "{t}");
            assert_eq!(h.run(t, &[9, 9]), Outcome::Undecodable, "{t}");
        }
        // Big-endian encodings decode too.
        let mut be = vec![0, 0, 0, 0];
        be.extend(rustdds::cdr_encoding::to_vec::<Clock, BigEndian>(&Clock { clock: Time { sec: 200, nanosec: 1 } }).unwrap());
        assert_eq!(decode::<Clock>(&be).unwrap().clock.sec, 200);
    }

    /// The smoke pass of every target: no crash, and every outcome reached.
    #[test]
    fn fuzz_smoke() {
        for t in TARGETS {
            let s = fuzz(t, 7, |n| n >= 3000);
            assert_eq!(s.crashes, 0, "{t}: {s:?}");
            assert!(s.undecodable > 0 && s.refused > 0 && s.accepted > 0, "{t}: {s:?}");
        }
    }
}
