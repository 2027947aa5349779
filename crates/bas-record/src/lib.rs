#![doc = include_str!("../README.md")]
pub mod foxglove;

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("recording {path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("recording: channel {0} was not created by this recorder")]
    UnknownChannel(u16),
}

/// A message type: its schema name (Foxglove keys on it) and its JSON Schema text.
#[derive(Clone, Copy, Debug)]
pub struct Schema {
    pub name: &'static str,
    pub json: &'static str,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Channel(u16);

pub struct Recorder {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    sequence: HashMap<u16, u32>,
    messages: u64,
}

/// Nanoseconds since the Unix epoch (MCAP's log time).
pub fn nanos(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

impl Recorder {
    pub fn create(path: &Path) -> Result<Self, RecordError> {
        let io = |m: String| RecordError::Io { path: path.to_path_buf(), message: m };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .map_err(|e| io(format!("creating {}: {e}", dir.display())))?;
        }
        let file = File::create(path).map_err(|e| io(e.to_string()))?;
        let writer = mcap::WriteOptions::new()
            .compression(None)
            .library("bas-record")
            .create(BufWriter::new(file))
            .map_err(|e| io(e.to_string()))?;
        Ok(Self { path: path.to_path_buf(), writer, sequence: HashMap::new(), messages: 0 })
    }

    fn io(&self, e: impl std::fmt::Display) -> RecordError {
        RecordError::Io { path: self.path.clone(), message: e.to_string() }
    }

    pub fn channel(&mut self, topic: &str, schema: Schema) -> Result<Channel, RecordError> {
        let sid = self
            .writer
            .add_schema(schema.name, "jsonschema", schema.json.as_bytes())
            .map_err(|e| self.io(e))?;
        let id = self
            .writer
            .add_channel(sid, topic, "json", &BTreeMap::new())
            .map_err(|e| self.io(e))?;
        self.sequence.insert(id, 0);
        Ok(Channel(id))
    }

    pub fn log<T: serde::Serialize>(
        &mut self,
        channel: Channel,
        time: SystemTime,
        message: &T,
    ) -> Result<(), RecordError> {
        let data = serde_json::to_vec(message).map_err(|e| self.io(e))?;
        let seq =
            self.sequence.get_mut(&channel.0).ok_or(RecordError::UnknownChannel(channel.0))?;
        let header = mcap::records::MessageHeader {
            channel_id: channel.0,
            sequence: *seq,
            log_time: nanos(time),
            publish_time: nanos(time),
        };
        *seq += 1;
        self.writer.write_to_known_channel(&header, &data).map_err(|e| self.io(e))?;
        self.messages += 1;
        Ok(())
    }

    /// Writes the summary and footer; returns how many messages the file holds.
    pub fn finish(mut self) -> Result<u64, RecordError> {
        self.writer.finish().map_err(|e| self.io(e))?;
        Ok(self.messages)
    }
}

/// Every message of an MCAP file as (topic, schema name, log time ns, JSON), for tests and tools.
pub fn read_json(
    path: &Path,
) -> Result<Vec<(String, String, u64, serde_json::Value)>, RecordError> {
    let io = |m: String| RecordError::Io { path: path.to_path_buf(), message: m };
    let bytes = std::fs::read(path).map_err(|e| io(e.to_string()))?;
    let mut out = Vec::new();
    for m in mcap::MessageStream::new(&bytes).map_err(|e| io(e.to_string()))? {
        let m = m.map_err(|e| io(e.to_string()))?;
        let schema = m.channel.schema.as_ref().map_or(String::new(), |s| s.name.clone());
        let v = serde_json::from_slice(&m.data)
            .map_err(|e| io(format!("message on {}: {e}", m.channel.topic)))?;
        out.push((m.channel.topic.clone(), schema, m.log_time, v));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_round_trip_with_schemas_and_sequences() {
        let dir = std::env::temp_dir().join(format!("bas-record-{}", std::process::id()));
        let path = dir.join("t.mcap");
        let mut r = Recorder::create(&path).unwrap();
        let img = r.channel("/camera/rgb", foxglove::RAW_IMAGE).unwrap();
        let joints = r.channel("/joints", foxglove::JOINT_STATES).unwrap();
        let t = UNIX_EPOCH + std::time::Duration::from_nanos(1_700_000_000_123_456_789);
        r.log(img, t, &foxglove::RawImage::rgb8(t, "cam", 2, 1, &[255, 0, 0, 0, 255, 0])).unwrap();
        for k in 0..3 {
            r.log(
                joints,
                t,
                &foxglove::JointStates::positions(t, &["j1", "j2"], &[0.1 * k as f64, -0.2]),
            )
            .unwrap();
        }
        assert_eq!(r.finish().unwrap(), 4);
        let msgs = read_json(&path).unwrap();
        assert_eq!(msgs.len(), 4);
        let (topic, schema, time, v) = &msgs[0];
        assert_eq!(
            (topic.as_str(), schema.as_str(), *time),
            ("/camera/rgb", "foxglove.RawImage", 1_700_000_000_123_456_789)
        );
        assert_eq!(v["timestamp"]["sec"], 1_700_000_000u64);
        assert_eq!(v["timestamp"]["nsec"], 123_456_789u64);
        assert_eq!(v["data"], "/wAAAP8A", "rgb8 bytes as standard base64");
        assert_eq!(v["step"], 6);
        assert_eq!(msgs[3].3["joints"][0]["position"], 0.2);
        assert_eq!(msgs[3].3["joints"][1]["name"], "j2");
        // Every schema is valid JSON with the title Foxglove keys on.
        for s in
            [foxglove::RAW_IMAGE, foxglove::COMPRESSED_IMAGE, foxglove::JOINT_STATES, foxglove::LOG]
        {
            let v: serde_json::Value = serde_json::from_str(s.json).unwrap();
            assert_eq!(v["title"], s.name);
        }
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn unwritable_paths_are_named() {
        let e = Recorder::create(Path::new("/proc/no/such/dir/x.mcap")).err().unwrap();
        assert!(e.to_string().contains("/proc/no/such/dir"), "{e}");
    }
}
