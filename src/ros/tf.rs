//! A minimal TF buffer: the latest transform of every frame in its parent, from `/tf` and `/tf_static`, and lookups
//! along the tree. Only what the node needs: where a sensor frame sits in a vehicle frame. Edges keep their latest
//! value (no time interpolation): sensor mounts are static, and the node never looks up moving frames in the past.
use super::msgs::{TFMessage, TransformStamped};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use std::collections::HashMap;

/// Longest parent chain followed: a cycle in a malformed tree ends there.
const MAX_DEPTH: usize = 64;

#[derive(Debug, Default)]
pub struct TfBuffer {
    /// child → (parent, child's pose in the parent).
    parents: HashMap<String, (String, Isometry3<f64>)>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TfError {
    #[error("transform {parent} → {child}: {why}")]
    Bad { parent: String, child: String, why: String },
}

fn isometry(t: &TransformStamped) -> Result<Isometry3<f64>, String> {
    let v = &t.transform.translation;
    let q = &t.transform.rotation;
    let all = [v.x, v.y, v.z, q.x, q.y, q.z, q.w];
    if all.iter().any(|x| !x.is_finite()) {
        return Err("non-finite value".into());
    }
    let norm = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
    if (norm - 1.0).abs() > 1e-3 {
        return Err(format!("quaternion norm {norm:.4}, not 1"));
    }
    Ok(Isometry3::from_parts(Translation3::new(v.x, v.y, v.z), UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z))))
}

/// tf2's frame names carry no leading slash.
fn frame(name: &str) -> &str {
    name.trim_start_matches('/')
}

impl TfBuffer {
    /// Take in a `/tf` or `/tf_static` message. A transform that cannot be one (non-finite, unnormalised rotation,
    /// empty or equal frame names) is refused with the others kept; the errors name each.
    pub fn update(&mut self, m: &TFMessage) -> Vec<TfError> {
        let mut errors = vec![];
        for t in &m.transforms {
            let (parent, child) = (frame(&t.header.frame_id), frame(&t.child_frame_id));
            let bad = |why: String| TfError::Bad { parent: parent.to_string(), child: child.to_string(), why };
            if parent.is_empty() || child.is_empty() || parent == child {
                errors.push(bad("empty or equal frame names".into()));
                continue;
            }
            match isometry(t) {
                Ok(iso) => {
                    self.parents.insert(child.to_string(), (parent.to_string(), iso));
                }
                Err(why) => errors.push(bad(why)),
            }
        }
        errors
    }

    /// `frame`'s pose in its root frame, with the chain of frames from it to the root.
    fn to_root(&self, frame: &str) -> (Isometry3<f64>, Vec<String>) {
        let (mut pose, mut chain) = (Isometry3::identity(), vec![frame.to_string()]);
        while let Some((parent, iso)) = self.parents.get(chain.last().expect("non-empty")) {
            if chain.len() > MAX_DEPTH || chain.contains(parent) {
                break;
            }
            pose = iso * pose;
            chain.push(parent.clone());
        }
        (pose, chain)
    }

    /// `source`'s pose in `target` (maps points in `source` to `target`), when both are in one tree.
    pub fn lookup(&self, target: &str, source: &str) -> Option<Isometry3<f64>> {
        let (target, source) = (frame(target), frame(source));
        if target == source {
            return Some(Isometry3::identity());
        }
        let (s, s_chain) = self.to_root(source);
        let (t, t_chain) = self.to_root(target);
        (s_chain.last() == t_chain.last() && (s_chain.len() > 1 || t_chain.len() > 1)).then(|| t.inverse() * s)
    }

    /// The first of `targets` that `source` can be looked up in, with the pose.
    pub fn lookup_any<'a>(&self, targets: &'a [String], source: &str) -> Option<(&'a str, Isometry3<f64>)> {
        targets.iter().find_map(|t| self.lookup(t, source).map(|iso| (t.as_str(), iso)))
    }

    pub fn knows(&self, name: &str) -> bool {
        let name = frame(name);
        self.parents.contains_key(name) || self.parents.values().any(|(p, _)| p == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::msgs::{Header, Quaternion as Q, Transform, Vector3};

    fn tf(parent: &str, child: &str, xyz: [f64; 3], yaw: f64) -> TransformStamped {
        let (s, c) = ((yaw / 2.0).sin(), (yaw / 2.0).cos());
        TransformStamped {
            header: Header { frame_id: parent.into(), ..Default::default() },
            child_frame_id: child.into(),
            transform: Transform { translation: Vector3 { x: xyz[0], y: xyz[1], z: xyz[2] }, rotation: Q { x: 0.0, y: 0.0, z: s, w: c } },
        }
    }

    #[test]
    fn chains_compose_and_invert_by_hand() {
        let mut b = TfBuffer::default();
        // map → ego_vehicle: at (10, 0), turned 90° left; ego_vehicle → ego_vehicle/lidar: 1 m ahead, 2 m up.
        let errs = b.update(&TFMessage { transforms: vec![tf("map", "ego_vehicle", [10.0, 0.0, 0.0], std::f64::consts::FRAC_PI_2), tf("/ego_vehicle", "ego_vehicle/lidar", [1.0, 0.0, 2.0], 0.0)] });
        assert!(errs.is_empty());
        // A point 3 m ahead of the LiDAR is 4 m ahead of the car, i.e. at (10, 4, 2) in the map.
        let p = b.lookup("map", "ego_vehicle/lidar").unwrap() * nalgebra::Point3::new(3.0, 0.0, 0.0);
        assert!((p - nalgebra::Point3::new(10.0, 4.0, 2.0)).norm() < 1e-12, "{p}");
        // The inverse direction, and the sibling-free identity.
        let q = b.lookup("ego_vehicle/lidar", "map").unwrap() * nalgebra::Point3::new(10.0, 4.0, 2.0);
        assert!((q - nalgebra::Point3::new(3.0, 0.0, 0.0)).norm() < 1e-12, "{q}");
        assert_eq!(b.lookup("ego_vehicle", "ego_vehicle"), Some(Isometry3::identity()));
        // Frames in no common tree, and unknown frames, have no transform.
        b.update(&TFMessage { transforms: vec![tf("odom", "other", [0.0; 3], 0.0)] });
        assert!(b.lookup("ego_vehicle", "other").is_none() && b.lookup("base_link", "nowhere").is_none());
        assert!(b.knows("ego_vehicle/lidar") && b.knows("map") && !b.knows("nowhere"));
        let targets = vec!["base_link".to_string(), "ego_vehicle".to_string()];
        assert_eq!(b.lookup_any(&targets, "ego_vehicle/lidar").map(|(t, _)| t), Some("ego_vehicle"));
    }

    #[test]
    fn transforms_that_cannot_be_are_refused_and_the_rest_kept() {
        let mut b = TfBuffer::default();
        let mut nan = tf("a", "b", [0.0; 3], 0.0);
        nan.transform.translation.x = f64::NAN;
        let mut unnormalised = tf("a", "c", [0.0; 3], 0.0);
        unnormalised.transform.rotation.w = 2.0;
        let errs = b.update(&TFMessage { transforms: vec![nan, unnormalised, tf("a", "a", [0.0; 3], 0.0), tf("a", "d", [1.0, 0.0, 0.0], 0.0)] });
        assert_eq!(errs.len(), 3, "{errs:?}");
        assert!(b.lookup("a", "d").is_some() && b.lookup("a", "b").is_none() && b.lookup("a", "c").is_none());
        // A cycle does not hang the lookup.
        b.update(&TFMessage { transforms: vec![tf("d", "a", [0.0; 3], 0.0)] });
        let _ = b.lookup("a", "zzz");
        let _ = b.lookup("d", "a");
    }
}
