//! The simulator's rosbag2 export decoded by the Rust `mcap` crate: every message, by its schema, into the
//! ros::msgs structs.
use endfuser::bag::from_cdr;
use endfuser::ros::msgs::{Clock, Float32, Image, Odometry, Path, PointCloud2};
use endfuser::dataset::route_dir;
use endfuser::sim::collect::{collect_route, CollectConfig};
use endfuser::sim::episode::EpisodeConfig;
use endfuser::sim::town::TownConfig;

#[test]
fn every_message_of_an_exported_drive_decodes() {
    let dir = tempfile::tempdir().unwrap();
    let episode = EpisodeConfig { town: TownConfig { seed: 0, ..Default::default() }, route_seed: 3, vehicles: 4, walkers: 2, max_seconds: 2.0, scenarios: vec![], noise: Default::default(), route_targets: Default::default() };
    collect_route(&CollectConfig { out: dir.path().into(), episode, save_every: 5, bag: true, shift_camera: None, perturb: None, rollout_labels: false }, 0).unwrap();
    let bytes = std::fs::read(route_dir(dir.path(), 0, 0).join("bag").join("bag.mcap")).unwrap();
    let mut n = 0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m.channel.schema.as_ref().unwrap();
        assert_eq!((schema.encoding.as_str(), m.channel.message_encoding.as_str()), ("ros2msg", "cdr"));
        match schema.name.as_str() {
            "sensor_msgs/msg/Image" => assert_eq!(from_cdr::<Image>(&m.data).unwrap().data.len(), 1024 * 256 * 4),
            "sensor_msgs/msg/PointCloud2" => {
                let c: PointCloud2 = from_cdr(&m.data).unwrap();
                assert_eq!(c.data.len() as u32, c.row_step * c.height);
            }
            "std_msgs/msg/Float32" => assert!(from_cdr::<Float32>(&m.data).unwrap().data >= 0.0),
            "nav_msgs/msg/Odometry" => assert_eq!(from_cdr::<Odometry>(&m.data).unwrap().header.frame_id, "map"),
            "nav_msgs/msg/Path" => assert!(!from_cdr::<Path>(&m.data).unwrap().poses.is_empty()),
            "rosgraph_msgs/msg/Clock" => assert!(from_cdr::<Clock>(&m.data).unwrap().clock.sec >= 1),
            other => panic!("unexpected schema {other}"),
        }
        n += 1;
    }
    // 2 s at 20 Hz: 40 × (clock, speed, odometry) + 8 × (image, cloud) + 1 route.
    assert_eq!(n, 40 * 3 + 8 * 2 + 1);
}
