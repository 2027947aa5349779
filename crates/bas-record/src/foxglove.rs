//! Foxglove's well-known message types in their JSON encoding: times as {sec, nsec}, bytes as
//! standard base64. Schemas follow foxglove-sdk's `schemas/jsonschema` (descriptions shortened).

use crate::Schema;
use base64::Engine as _;
use serde::Serialize;
use std::time::{SystemTime, UNIX_EPOCH};

#[derive(Clone, Copy, Debug, Serialize, PartialEq, Eq)]
pub struct Time {
    pub sec: u64,
    pub nsec: u32,
}

impl From<SystemTime> for Time {
    fn from(t: SystemTime) -> Self {
        let d = t.duration_since(UNIX_EPOCH).unwrap_or_default();
        Self { sec: d.as_secs(), nsec: d.subsec_nanos() }
    }
}

/// The `time` sub-schema, for custom schemas that carry a Foxglove timestamp.
pub const TIME_SCHEMA: &str = r#"{"type":"object","title":"time","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}}"#;

macro_rules! schema {
    ($name:literal, $props:literal, $required:literal) => {
        Schema {
            name: $name,
            json: concat!(
                r#"{"title":""#,
                $name,
                r#"","type":"object","properties":{"#,
                $props,
                r#"},"required":["#,
                $required,
                "]}"
            ),
        }
    };
}

pub const RAW_IMAGE: Schema = schema!(
    "foxglove.RawImage",
    r#""timestamp":{"type":"object","title":"time","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"frame_id":{"type":"string"},"width":{"type":"integer","minimum":0},"height":{"type":"integer","minimum":0},"encoding":{"type":"string"},"step":{"type":"integer","minimum":0},"data":{"type":"string","contentEncoding":"base64"}"#,
    r#""timestamp","frame_id","width","height","encoding","step","data""#
);

pub const COMPRESSED_IMAGE: Schema = schema!(
    "foxglove.CompressedImage",
    r#""timestamp":{"type":"object","title":"time","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"frame_id":{"type":"string"},"data":{"type":"string","contentEncoding":"base64"},"format":{"type":"string","description":"jpeg, png, webp or avif"}"#,
    r#""timestamp","frame_id","data","format""#
);

pub const JOINT_STATES: Schema = schema!(
    "foxglove.JointStates",
    r#""timestamp":{"type":"object","title":"time","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"joints":{"type":"array","items":{"type":"object","title":"foxglove.JointState","properties":{"name":{"type":"string"},"position":{"type":"number"},"velocity":{"type":"number"},"effort":{"type":"number"}},"required":["name"]}}"#,
    r#""timestamp","joints""#
);

pub const LOG: Schema = schema!(
    "foxglove.Log",
    r#""timestamp":{"type":"object","title":"time","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"level":{"type":"integer","description":"0 unknown, 1 debug, 2 info, 3 warning, 4 error, 5 fatal"},"message":{"type":"string"},"name":{"type":"string"},"file":{"type":"string"},"line":{"type":"integer","minimum":0}"#,
    r#""timestamp","level","message","name","file","line""#
);

#[derive(Clone, Debug, Serialize)]
pub struct RawImage {
    pub timestamp: Time,
    pub frame_id: String,
    pub width: u32,
    pub height: u32,
    pub encoding: &'static str,
    pub step: u32,
    /// Base64.
    pub data: String,
}

impl RawImage {
    fn new(
        t: SystemTime,
        frame_id: &str,
        width: u32,
        height: u32,
        encoding: &'static str,
        bytes_per_pixel: u32,
        data: &[u8],
    ) -> Self {
        debug_assert_eq!(data.len(), (width * height * bytes_per_pixel) as usize);
        Self {
            timestamp: t.into(),
            frame_id: frame_id.into(),
            width,
            height,
            encoding,
            step: width * bytes_per_pixel,
            data: base64::engine::general_purpose::STANDARD.encode(data),
        }
    }

    pub fn rgb8(t: SystemTime, frame_id: &str, width: u32, height: u32, data: &[u8]) -> Self {
        Self::new(t, frame_id, width, height, "rgb8", 3, data)
    }

    pub fn mono8(t: SystemTime, frame_id: &str, width: u32, height: u32, data: &[u8]) -> Self {
        Self::new(t, frame_id, width, height, "mono8", 1, data)
    }

    /// Depth in millimetres, little-endian u16 (`16UC1`; 0 = no return), as depth cameras send it.
    pub fn depth_mm(
        t: SystemTime,
        frame_id: &str,
        width: u32,
        height: u32,
        depth_m: &[f32],
    ) -> Self {
        let bytes: Vec<u8> = depth_m
            .iter()
            .flat_map(|&v| {
                (if v.is_finite() { (v * 1000.0).round().clamp(0.0, 65535.0) as u16 } else { 0 })
                    .to_le_bytes()
            })
            .collect();
        Self::new(t, frame_id, width, height, "16UC1", 2, &bytes)
    }
}

/// An encoded image (PNG here: lossless, so masks keep their exact colours).
#[derive(Clone, Debug, Serialize)]
pub struct CompressedImage {
    pub timestamp: Time,
    pub frame_id: String,
    /// Base64 of the encoded bytes.
    pub data: String,
    pub format: &'static str,
}

impl CompressedImage {
    pub fn png(t: SystemTime, frame_id: &str, png_bytes: &[u8]) -> Self {
        Self {
            timestamp: t.into(),
            frame_id: frame_id.into(),
            data: base64::engine::general_purpose::STANDARD.encode(png_bytes),
            format: "png",
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct JointState {
    pub name: String,
    pub position: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct JointStates {
    pub timestamp: Time,
    pub joints: Vec<JointState>,
}

impl JointStates {
    pub fn positions(t: SystemTime, names: &[&str], positions: &[f64]) -> Self {
        Self {
            timestamp: t.into(),
            joints: names
                .iter()
                .zip(positions)
                .map(|(n, &p)| JointState { name: (*n).into(), position: p })
                .collect(),
        }
    }
}

#[derive(Clone, Copy, Debug, Serialize)]
#[repr(u8)]
pub enum Level {
    Debug = 1,
    Info = 2,
    Warning = 3,
    Error = 4,
}

#[derive(Clone, Debug, Serialize)]
pub struct Log {
    pub timestamp: Time,
    pub level: u8,
    pub message: String,
    pub name: String,
    pub file: String,
    pub line: u32,
}

impl Log {
    pub fn new(t: SystemTime, level: Level, name: &str, message: String) -> Self {
        Self {
            timestamp: t.into(),
            level: level as u8,
            message,
            name: name.into(),
            file: String::new(),
            line: 0,
        }
    }
}
