//! rosbag2 (MCAP storage, metadata version 9) writing: CDR payloads from the `ros::msgs` serde structs, `ros2msg`
//! schemas, and the `metadata.yaml` that rosbag2 / rosbags expect next to the `.mcap` file.
mod ros2msg_defs;

use anyhow::{Context, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// CDR little-endian with the 4-byte encapsulation header (`00 01 00 00`), as rosbag2 stores messages.
pub fn to_cdr<T: Serialize>(msg: &T) -> Result<Vec<u8>> {
    let body = rustdds::cdr_encoding::to_vec::<T, byteorder::LittleEndian>(msg).map_err(|e| anyhow::anyhow!("CDR: {e}"))?;
    let mut out = Vec::with_capacity(body.len() + 4);
    out.extend_from_slice(&[0, 1, 0, 0]);
    out.extend_from_slice(&body);
    Ok(out)
}

/// Decode a rosbag2 CDR payload (skipping the encapsulation header).
pub fn from_cdr<T: serde::de::DeserializeOwned>(data: &[u8]) -> Result<T> {
    anyhow::ensure!(data.len() >= 4 && data[..2] == [0, 1], "not little-endian CDR");
    Ok(rustdds::cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(&data[4..]).map_err(|e| anyhow::anyhow!("CDR: {e}"))?.0)
}

struct Channel {
    id: u16,
    msgtype: String,
    count: u64,
    qos: &'static str,
}

pub struct BagWriter {
    dir: PathBuf,
    mcap: mcap::Writer<BufWriter<std::fs::File>>,
    schemas: BTreeMap<String, u16>,
    channels: BTreeMap<String, Channel>,
    seq: u32,
    start: u64,
    end: u64,
}

/// QoS text in rosbag2's metadata format for the latched route and for everything else.
const QOS_RELIABLE: &str = "- history: keep_last\n  depth: 10\n  reliability: reliable\n  durability: volatile\n  deadline: {sec: 9223372036, nsec: 854775807}\n  lifespan: {sec: 9223372036, nsec: 854775807}\n  liveliness: automatic\n  liveliness_lease_duration: {sec: 9223372036, nsec: 854775807}\n  avoid_ros_namespace_conventions: false";
const QOS_LATCHED: &str = "- history: keep_last\n  depth: 1\n  reliability: reliable\n  durability: transient_local\n  deadline: {sec: 9223372036, nsec: 854775807}\n  lifespan: {sec: 9223372036, nsec: 854775807}\n  liveliness: automatic\n  liveliness_lease_duration: {sec: 9223372036, nsec: 854775807}\n  avoid_ros_namespace_conventions: false";

impl BagWriter {
    /// Create the bag directory `dir` (it must not exist) with `<name>.mcap` inside.
    pub fn create(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let name = dir.file_name().and_then(|n| n.to_str()).unwrap_or("bag").to_string();
        let f = std::fs::File::create(dir.join(format!("{name}.mcap")))?;
        // Profile "ros2" is what rosbag2 and rosbags check for.
        let mcap = mcap::WriteOptions::new().profile("ros2").library("endfuser").create(BufWriter::new(f))?;
        Ok(Self { dir: dir.into(), mcap, schemas: BTreeMap::new(), channels: BTreeMap::new(), seq: 0, start: u64::MAX, end: 0 })
    }

    /// Write `msg` (of ROS type `msgtype`, e.g. `sensor_msgs/msg/Image`) on `topic` at `t_ns`.
    pub fn write<T: Serialize>(&mut self, topic: &str, msgtype: &str, t_ns: u64, msg: &T) -> Result<()> {
        if !self.channels.contains_key(topic) {
            let sid = match self.schemas.get(msgtype) {
                Some(&id) => id,
                None => {
                    let def = ros2msg_defs::DEFS.iter().find(|(n, _)| *n == msgtype).map(|(_, d)| *d).with_context(|| format!("no message definition for {msgtype}"))?;
                    let id = self.mcap.add_schema(msgtype, "ros2msg", def.as_bytes())?;
                    self.schemas.insert(msgtype.into(), id);
                    id
                }
            };
            let qos = if msgtype == "nav_msgs/msg/Path" { QOS_LATCHED } else { QOS_RELIABLE };
            let meta = BTreeMap::from([("offered_qos_profiles".to_string(), qos.to_string())]);
            let id = self.mcap.add_channel(sid, topic, "cdr", &meta)?;
            self.channels.insert(topic.into(), Channel { id, msgtype: msgtype.into(), count: 0, qos });
        }
        let ch = self.channels.get_mut(topic).unwrap();
        ch.count += 1;
        self.seq += 1;
        self.start = self.start.min(t_ns);
        self.end = self.end.max(t_ns);
        self.mcap.write_to_known_channel(&mcap::records::MessageHeader { channel_id: ch.id, sequence: self.seq, log_time: t_ns, publish_time: t_ns }, &to_cdr(msg)?)?;
        Ok(())
    }

    /// Close the MCAP file and write `metadata.yaml` (rosbag2 version 9).
    pub fn finish(mut self) -> Result<PathBuf> {
        self.mcap.finish()?;
        let name = self.dir.file_name().and_then(|n| n.to_str()).unwrap_or("bag").to_string();
        let total: u64 = self.channels.values().map(|c| c.count).sum();
        let (start, dur) = if total == 0 { (0, 0) } else { (self.start, self.end - self.start) };
        let indent = |s: &str, n: usize| s.lines().map(|l| format!("{}{l}", " ".repeat(n))).collect::<Vec<_>>().join("\n");
        let mut y = format!(
            "rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: mcap\n  duration:\n    nanoseconds: {dur}\n  starting_time:\n    nanoseconds_since_epoch: {start}\n  message_count: {total}\n  topics_with_message_count:\n"
        );
        for (topic, c) in &self.channels {
            let def = ros2msg_defs::DEFS.iter().find(|(n, _)| *n == c.msgtype).map(|(_, d)| *d).with_context(|| format!("no message definition for {}", c.msgtype))?;
            let hash = crate::ros::type_hash::rihs01(&c.msgtype, def)?;
            y += &format!(
                "    - topic_metadata:\n        name: {topic}\n        type: {}\n        serialization_format: cdr\n        offered_qos_profiles:\n{}\n        type_description_hash: {hash}\n      message_count: {}\n",
                c.msgtype,
                indent(c.qos, 10),
                c.count
            );
        }
        y += &format!(
            "  compression_format: \"\"\n  compression_mode: \"\"\n  relative_file_paths:\n    - {name}.mcap\n  files:\n    - path: {name}.mcap\n      starting_time:\n        nanoseconds_since_epoch: {start}\n      duration:\n        nanoseconds: {dur}\n      message_count: {total}\n  custom_data: ~\n  ros_distro: jazzy\n"
        );
        std::fs::write(self.dir.join("metadata.yaml"), y)?;
        Ok(self.dir)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::msgs::{Float32, Header, Image, Time};

    #[test]
    fn mcap_roundtrip_with_the_mcap_crate() {
        let dir = tempfile::tempdir().unwrap();
        let bag = dir.path().join("b");
        let mut w = BagWriter::create(&bag).unwrap();
        let img = Image { header: Header { stamp: Time { sec: 3, nanosec: 5 }, frame_id: "cam".into() }, height: 2, width: 2, encoding: "bgra8".into(), is_bigendian: 0, step: 8, data: (0..16).collect() };
        w.write("/cam", "sensor_msgs/msg/Image", 3_000_000_005, &img).unwrap();
        w.write("/speed", "std_msgs/msg/Float32", 3_000_000_006, &Float32 { data: 4.5 }).unwrap();
        let dir_out = w.finish().unwrap();
        let bytes = std::fs::read(dir_out.join("b.mcap")).unwrap();
        let msgs: Vec<_> = mcap::MessageStream::new(&bytes).unwrap().map(|m| m.unwrap()).collect();
        assert_eq!(msgs.len(), 2);
        assert_eq!(msgs[0].channel.schema.as_ref().unwrap().encoding, "ros2msg");
        let back: Image = from_cdr(&msgs[0].data).unwrap();
        assert_eq!(back, img);
        let f: Float32 = from_cdr(&msgs[1].data).unwrap();
        assert_eq!(f.data, 4.5);
        assert!(std::fs::read_to_string(dir_out.join("metadata.yaml")).unwrap().contains("message_count: 2"));
    }
}
