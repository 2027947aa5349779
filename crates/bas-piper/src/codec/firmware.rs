//! What the firmware version decides (MIT layout, the MIT move-mode code, speed units), and the
//! version itself, assembled from 0x4AF replies.

use serde::{Deserialize, Serialize};

/// MIT frame layout (0x15A-0x15F).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum MitLayout {
    /// Torque 8 bit in [-8, 8] N m, CRC nibble in B7 (before S-V1.8-8).
    V2,
    /// Torque 12 bit in [-16, 16] N m, no CRC (from S-V1.8-8).
    V3,
}

/// What the firmware version decides. Read it (0x4AF) before sending MIT frames.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FirmwareProfile {
    pub mit: MitLayout,
    pub mit_move_mode: u8,
    /// Unit of 0x473 B5-6 max speed in rad/s: 0.01 from S-V1.5-8, 0.001 before.
    pub speed_unit: f64,
}

impl FirmwareProfile {
    /// From a software version such as "S-V1.8-2". `None` if it cannot be read.
    pub fn from_version(v: &str) -> Option<Self> {
        let (major, minor, patch) = parse_version(v)?;
        let at_least = |a: (u32, u32, u32)| (major, minor, patch) >= a;
        Some(Self {
            mit: if at_least((1, 8, 8)) { MitLayout::V3 } else { MitLayout::V2 },
            mit_move_mode: if at_least((1, 8, 8)) { 0x06 } else { 0x04 },
            speed_unit: if at_least((1, 5, 8)) { 0.01 } else { 0.001 },
        })
    }

    /// Before the version is known: the current firmware's units (S-V1.8-2).
    pub fn default_current() -> Self {
        Self { mit: MitLayout::V2, mit_move_mode: 0x04, speed_unit: 0.01 }
    }
}

/// "S-V1.8-2" -> (1, 8, 2).
pub fn parse_version(v: &str) -> Option<(u32, u32, u32)> {
    let rest = &v[v.find("S-V")? + 3..];
    let (mm, patch) = rest.split_once('-')?;
    let (major, minor) = mm.split_once('.')?;
    let digits = |s: &str| {
        s.chars().take_while(char::is_ascii_digit).collect::<String>().parse::<u32>().ok()
    };
    Some((digits(major)?, digits(minor)?, digits(patch)?))
}

/// Collects 0x4AF reply frames and finds the software version ("S-V" + 5 characters), as the
/// vendor SDK does.
#[derive(Default, Debug)]
pub struct FirmwareAssembler {
    bytes: Vec<u8>,
}

impl FirmwareAssembler {
    pub fn push(&mut self, chunk: [u8; 8]) {
        if self.bytes.len() < 4096 {
            self.bytes.extend_from_slice(&chunk);
        }
    }
    pub fn software_version(&self) -> Option<String> {
        let pos = self.bytes.windows(3).position(|w| w == b"S-V")?;
        let v = self.bytes.get(pos..pos + 8)?;
        Some(String::from_utf8_lossy(v).into_owned())
    }
}
