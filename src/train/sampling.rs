//! Which frames an epoch visits: every frame once, plus extra copies of rare situations (pull-aways, turns,
//! stops behind a vehicle), less any frames left out (red-light stops).
use crate::dataset::reader::Situation;
use crate::planning::{candidate_speed, trajectories};
use anyhow::{bail, Result};
use tch::Tensor;

/// A pull-away frame: the ego stands (under TF++'s standing-still speed) and the label's Algorithm 1 speed is at or
/// above the brake threshold.
pub fn is_pull_away(ego_speed: f64, label_speed: f64, brake_speed: f64) -> bool {
    ego_speed < crate::planning::creep::TFPP_STILL_SPEED && label_speed >= brake_speed
}

/// Algorithm 1's speed of each label trajectory in `waypoints` (N, 8, 2), m/s.
pub fn label_speeds(waypoints: &Tensor) -> Result<Vec<f64>> {
    let wps: Vec<f32> = Vec::try_from(waypoints.flatten(0, -1))?;
    Ok(trajectories(&wps).map(|t| candidate_speed(&t)).collect())
}

/// The pull-away frames ([`is_pull_away`]) among `speeds` (N, 1) and label `waypoints` (N, 8, 2).
pub fn pull_away_frames(speeds: &Tensor, waypoints: &Tensor, brake_speed: f64) -> Result<Vec<i64>> {
    let ego: Vec<f32> = Vec::try_from(speeds.flatten(0, -1))?;
    Ok(label_speeds(waypoints)?.into_iter().zip(ego).enumerate().filter(|(_, (l, v))| is_pull_away(*v as f64, *l, brake_speed)).map(|(i, _)| i as i64).collect())
}

/// Each target point's bearing off the heading, degrees, CARLA sign (positive right), from `target_points` (N, 2;
/// CARLA ego frame, x forward).
pub fn target_bearings_deg(target_points: &Tensor) -> Result<Vec<f64>> {
    let tp: Vec<f32> = Vec::try_from(target_points.flatten(0, -1))?;
    Ok(tp.chunks_exact(2).map(|p| (p[1] as f64).atan2(p[0] as f64).to_degrees()).collect())
}

/// The turning frames among `target_points` (N, 2; CARLA ego frame): those whose target bearing is `min_deg` or
/// more to either side.
pub fn turn_frames(target_points: &Tensor, min_deg: f64) -> Result<Vec<i64>> {
    frames_with_bearing(target_points, |b| b.abs() >= min_deg)
}

/// The left-turning frames: target bearing `min_deg` or more to the left (CARLA's negative y).
pub fn left_turn_frames(target_points: &Tensor, min_deg: f64) -> Result<Vec<i64>> {
    frames_with_bearing(target_points, |b| -b >= min_deg)
}

fn frames_with_bearing(target_points: &Tensor, keep: impl Fn(f64) -> bool) -> Result<Vec<i64>> {
    Ok(target_bearings_deg(target_points)?.into_iter().enumerate().filter(|&(_, b)| keep(b)).map(|(i, _)| i as i64).collect())
}

/// The frames where the expert stops for the vehicle ahead: the label's Algorithm 1 speed is under `brake_speed` and
/// the first hazard its measurements name ([`Situation`]) is `vehicle_hazard` (a red light, named first, wins).
/// `situations` are the frames' in order, `waypoints` their labels (N, 8, 2).
pub fn vehicle_stop_frames(situations: &[Situation], waypoints: &Tensor, brake_speed: f64) -> Result<Vec<i64>> {
    let speeds = label_speeds(waypoints)?;
    if speeds.len() != situations.len() {
        bail!("{} situations for {} label trajectories", situations.len(), speeds.len());
    }
    Ok(speeds
        .into_iter()
        .zip(situations)
        .enumerate()
        .filter(|(_, (l, s))| s.hazard == Some("vehicle_hazard") && *l < brake_speed)
        .map(|(i, _)| i as i64)
        .collect())
}

/// The frames whose first hazard ([`Situation`]) is `light_hazard`: a red light within 10 m of the expert.
pub fn red_light_frames(situations: &[Situation]) -> Vec<i64> {
    situations.iter().enumerate().filter(|(_, s)| s.hazard == Some("light_hazard")).map(|(i, _)| i as i64).collect()
}

/// `order` (frame indices below `frames`, repeats allowed) with every copy of the `dropped` frames taken out.
pub fn without_frames(mut order: Vec<i64>, dropped: &[i64], frames: i64) -> Vec<i64> {
    let mut keep = vec![true; frames as usize];
    dropped.iter().for_each(|&i| keep[i as usize] = false);
    order.retain(|&i| keep[i as usize]);
    order
}

/// One epoch's frame order before shuffling: every frame once, then for each `(frames, copies)` of `extras`,
/// `copies` more of each of those frames.
pub fn epoch_order(frames: i64, extras: &[(&[i64], usize)]) -> Vec<i64> {
    let extra = extras.iter().flat_map(|(idx, copies)| (0..*copies).flat_map(move |_| idx.iter().copied()));
    (0..frames).chain(extra).collect()
}


#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pull_away_frames_by_hand() {
        // Three frames: standing with a label that drives off (wp1 → wp3 covers 1 m: 2 m/s), standing with a
        // label that stays, moving with one that drives off.
        let go: Vec<f32> = (0..8).flat_map(|w| [0.5 * w as f32, 0.0]).collect();
        let stay = vec![0.0f32; 16];
        let wps = Tensor::from_slice(&[go.clone(), stay, go].concat()).view([3, 8, 2]);
        let speeds = Tensor::from_slice(&[0.0f32, 0.05, 3.0]).view([3, 1]);
        assert_eq!(pull_away_frames(&speeds, &wps, 0.4).unwrap(), vec![0]);
        assert_eq!(epoch_order(4, &[(&[0, 2], 2)]), vec![0, 1, 2, 3, 0, 2, 0, 2]);
        assert_eq!(epoch_order(4, &[(&[0, 2], 0)]), vec![0, 1, 2, 3]);
        assert_eq!(epoch_order(4, &[(&[0], 1), (&[3], 2)]), vec![0, 1, 2, 3, 0, 3, 3]);
        assert_eq!(without_frames(vec![0, 1, 2, 3, 0, 3, 3], &[3, 1], 4), vec![0, 2, 0]);
        assert_eq!(without_frames(vec![0, 1, 2], &[], 3), vec![0, 1, 2]);
    }

    #[test]
    fn turn_frames_by_hand() {
        // Bearings (CARLA, y right): 0°, 45° right, 29.7° left (atan(0.57)), 30.3° left (atan(0.585)), 120° left
        // (behind), 90° right.
        let tp = Tensor::from_slice(&[20.0f32, 0.0, 10.0, 10.0, 10.0, -5.7, 10.0, -5.85, -5.0, -8.66, 0.0, 3.0]).view([6, 2]);
        assert_eq!(turn_frames(&tp, 30.0).unwrap(), vec![1, 3, 4, 5]);
        assert_eq!(turn_frames(&tp, 50.0).unwrap(), vec![4, 5]);
        assert_eq!(left_turn_frames(&tp, 30.0).unwrap(), vec![3, 4]);
        assert_eq!(left_turn_frames(&tp, 130.0).unwrap(), Vec::<i64>::new());
    }

    #[test]
    fn vehicle_stop_frames_by_hand() {
        // Four frames: a stop for a vehicle, a stop for a red light with a vehicle ahead too (the light is named
        // first), driving with a vehicle ahead (wp1 → wp3 covers 1 m: 2 m/s), a stop with no hazard.
        let go: Vec<f32> = (0..8).flat_map(|w| [0.5 * w as f32, 0.0]).collect();
        let stay = vec![0.0f32; 16];
        let wps = Tensor::from_slice(&[stay.clone(), stay.clone(), go, stay].concat()).view([4, 8, 2]);
        let m = |flags: &[&str]| Situation::of(&serde_json::Value::Object(flags.iter().map(|k| (k.to_string(), true.into())).collect()));
        let sits = [m(&["vehicle_hazard"]), m(&["vehicle_hazard", "light_hazard"]), m(&["vehicle_hazard", "junction"]), m(&[])];
        assert_eq!(sits[1].hazard, Some("light_hazard"));
        assert_eq!(vehicle_stop_frames(&sits, &wps, 0.4).unwrap(), vec![0]);
        assert!(vehicle_stop_frames(&sits[..3], &wps, 0.4).is_err());
        assert_eq!(label_speeds(&wps).unwrap(), vec![0.0, 0.0, 2.0, 0.0]);
        // Only frame 1 names a red light (first, ahead of its vehicle).
        assert_eq!(red_light_frames(&sits), vec![1]);
        assert_eq!(red_light_frames(&[m(&["light_hazard", "junction"]), m(&["junction"])]), vec![0]);
    }
}
