//! rosbag2 bags (MCAP storage, metadata version 9): CDR payloads from the `ros::msgs` serde structs or as they
//! came off the wire, `ros2msg` schemas, MCAP metadata records, and the `metadata.yaml` that rosbag2 / rosbags expect
//! next to the `.mcap` file. The simulator's `--bag` recordings and the node's recorder write through it.
pub mod ros2msg_defs;
pub mod type_hash;

use serde::Serialize;
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum BagError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("CDR: {0}")]
    Cdr(String),
    #[error("no message definition for {0} (bag::ros2msg_defs)")]
    NoDefinition(String),
    #[error("topic {0} was not added to the bag")]
    UnknownTopic(String),
    #[error(transparent)]
    TypeHash(#[from] type_hash::TypeHashError),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> BagError + '_ {
    move |source| BagError::Io { path: path.display().to_string(), source }
}

/// CDR little-endian with the 4-byte encapsulation header (`00 01 00 00`), as rosbag2 stores messages.
pub fn to_cdr<T: Serialize>(msg: &T) -> Result<Vec<u8>, BagError> {
    let body = rustdds::cdr_encoding::to_vec::<T, byteorder::LittleEndian>(msg).map_err(|e| BagError::Cdr(e.to_string()))?;
    let mut out = Vec::with_capacity(body.len() + 4);
    out.extend_from_slice(&[0, 1, 0, 0]);
    out.extend_from_slice(&body);
    Ok(out)
}

/// Decode a rosbag2 CDR payload (skipping the encapsulation header), little- or big-endian.
pub fn from_cdr<T: serde::de::DeserializeOwned>(data: &[u8]) -> Result<T, BagError> {
    let err = |e: rustdds::cdr_encoding::Error| BagError::Cdr(e.to_string());
    match data {
        [0, 1, _, _, body @ ..] => Ok(rustdds::cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(body).map_err(err)?.0),
        [0, 0, _, _, body @ ..] => Ok(rustdds::cdr_encoding::from_bytes::<T, byteorder::BigEndian>(body).map_err(err)?.0),
        _ => Err(BagError::Cdr("no CDR encapsulation header".into())),
    }
}

/// The definition of `msgtype` (`pkg/msg/Type`) in the `ros2msg` format.
pub fn definition(msgtype: &str) -> Result<&'static str, BagError> {
    ros2msg_defs::DEFS.iter().find(|(n, _)| *n == msgtype).map(|(_, d)| *d).ok_or_else(|| BagError::NoDefinition(msgtype.into()))
}

/// The QoS a topic was offered with, in rosbag2's metadata format (what a player offers again).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OfferedQos {
    pub reliable: bool,
    pub transient_local: bool,
    pub depth: usize,
}

impl OfferedQos {
    pub const RELIABLE: OfferedQos = OfferedQos { reliable: true, transient_local: false, depth: 10 };
    pub const LATCHED: OfferedQos = OfferedQos { reliable: true, transient_local: true, depth: 1 };

    fn yaml(&self) -> String {
        let inf = "{sec: 9223372036, nsec: 854775807}";
        format!(
            "- history: keep_last\n  depth: {}\n  reliability: {}\n  durability: {}\n  deadline: {inf}\n  lifespan: {inf}\n  liveliness: automatic\n  liveliness_lease_duration: {inf}\n  avoid_ros_namespace_conventions: false",
            self.depth,
            if self.reliable { "reliable" } else { "best_effort" },
            if self.transient_local { "transient_local" } else { "volatile" }
        )
    }
}

struct Channel {
    id: u16,
    msgtype: String,
    count: u64,
    qos: OfferedQos,
}

pub struct BagWriter {
    dir: PathBuf,
    name: String,
    mcap: mcap::Writer<BufWriter<std::fs::File>>,
    schemas: BTreeMap<String, u16>,
    channels: BTreeMap<String, Channel>,
    seq: u32,
    start: u64,
    end: u64,
}

impl BagWriter {
    /// Create the bag directory `dir` with `<dir's name>.mcap` inside.
    pub fn create(dir: &Path) -> Result<Self, BagError> {
        Self::create_named(dir, dir.file_name().and_then(|n| n.to_str()).unwrap_or("bag"))
    }

    /// Create the bag directory `dir` with `<name>.mcap` inside (a bag written under a temporary directory name).
    pub fn create_named(dir: &Path, name: &str) -> Result<Self, BagError> {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let name = name.to_string();
        let path = dir.join(format!("{name}.mcap"));
        let f = std::fs::File::create(&path).map_err(io(&path))?;
        // Profile "ros2" is what rosbag2 and rosbags check for.
        let mcap = mcap::WriteOptions::new().profile("ros2").library("endfuser").create(BufWriter::new(f))?;
        Ok(Self { dir: dir.into(), name, mcap, schemas: BTreeMap::new(), channels: BTreeMap::new(), seq: 0, start: u64::MAX, end: 0 })
    }

    /// Add `topic` with messages of `msgtype` (e.g. `sensor_msgs/msg/Image`), offered with `qos`; adding it again
    /// changes nothing.
    pub fn add_topic(&mut self, topic: &str, msgtype: &str, qos: OfferedQos) -> Result<(), BagError> {
        if self.channels.contains_key(topic) {
            return Ok(());
        }
        let sid = match self.schemas.get(msgtype) {
            Some(&id) => id,
            None => {
                let id = self.mcap.add_schema(msgtype, "ros2msg", definition(msgtype)?.as_bytes())?;
                self.schemas.insert(msgtype.into(), id);
                id
            }
        };
        let meta = BTreeMap::from([("offered_qos_profiles".to_string(), qos.yaml())]);
        let id = self.mcap.add_channel(sid, topic, "cdr", &meta)?;
        self.channels.insert(topic.into(), Channel { id, msgtype: msgtype.into(), count: 0, qos });
        Ok(())
    }

    /// Write `msg` (of ROS type `msgtype`) on `topic` at `t_ns`; a topic seen first here is offered reliably (a
    /// `nav_msgs/msg/Path`, the route, latched).
    pub fn write<T: Serialize>(&mut self, topic: &str, msgtype: &str, t_ns: u64, msg: &T) -> Result<(), BagError> {
        let qos = if msgtype == "nav_msgs/msg/Path" { OfferedQos::LATCHED } else { OfferedQos::RELIABLE };
        self.add_topic(topic, msgtype, qos)?;
        self.write_cdr(topic, t_ns, &to_cdr(msg)?)
    }

    /// Write a serialized message (CDR with its encapsulation header, as it came) on an added `topic`, received at
    /// `t_ns`.
    pub fn write_cdr(&mut self, topic: &str, t_ns: u64, cdr: &[u8]) -> Result<(), BagError> {
        let ch = self.channels.get_mut(topic).ok_or_else(|| BagError::UnknownTopic(topic.into()))?;
        ch.count += 1;
        self.seq += 1;
        self.start = self.start.min(t_ns);
        self.end = self.end.max(t_ns);
        self.mcap.write_to_known_channel(&mcap::records::MessageHeader { channel_id: ch.id, sequence: self.seq, log_time: t_ns, publish_time: t_ns }, cdr)?;
        Ok(())
    }

    /// An MCAP metadata record: `name` with string key-value pairs.
    pub fn metadata(&mut self, name: &str, values: BTreeMap<String, String>) -> Result<(), BagError> {
        self.mcap.write_metadata(&mcap::records::Metadata { name: name.into(), metadata: values })?;
        Ok(())
    }

    /// Close the MCAP file and write `metadata.yaml` (rosbag2 version 9).
    pub fn finish(mut self) -> Result<PathBuf, BagError> {
        self.mcap.finish()?;
        let name = self.name.clone();
        let total: u64 = self.channels.values().map(|c| c.count).sum();
        let (start, dur) = if total == 0 { (0, 0) } else { (self.start, self.end - self.start) };
        let indent = |s: &str, n: usize| s.lines().map(|l| format!("{}{l}", " ".repeat(n))).collect::<Vec<_>>().join("\n");
        let mut y = format!(
            "rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: mcap\n  duration:\n    nanoseconds: {dur}\n  starting_time:\n    nanoseconds_since_epoch: {start}\n  message_count: {total}\n  topics_with_message_count:\n"
        );
        for (topic, c) in &self.channels {
            let hash = type_hash::rihs01(&c.msgtype, definition(&c.msgtype)?)?;
            y += &format!(
                "    - topic_metadata:\n        name: {topic}\n        type: {}\n        serialization_format: cdr\n        offered_qos_profiles:\n{}\n        type_description_hash: {hash}\n      message_count: {}\n",
                c.msgtype,
                indent(&c.qos.yaml(), 10),
                c.count
            );
        }
        y += &format!(
            "  compression_format: \"\"\n  compression_mode: \"\"\n  relative_file_paths:\n    - {name}.mcap\n  files:\n    - path: {name}.mcap\n      starting_time:\n        nanoseconds_since_epoch: {start}\n      duration:\n        nanoseconds: {dur}\n      message_count: {total}\n  custom_data: ~\n  ros_distro: jazzy\n"
        );
        let meta = self.dir.join("metadata.yaml");
        std::fs::write(&meta, y).map_err(io(&meta))?;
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
