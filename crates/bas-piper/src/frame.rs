//! A classical CAN 2.0 frame with an 11-bit id, as the PiPER speaks it.

use std::fmt;

#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct CanFrame {
    pub id: u16,
    pub len: u8,
    pub data: [u8; 8],
}

impl CanFrame {
    /// An 8-byte frame (the PiPER always sends DLC 8, unused bytes zero).
    pub fn new(id: u16, data: [u8; 8]) -> Self {
        Self { id, len: 8, data }
    }

    pub fn bytes(&self) -> &[u8] {
        &self.data[..usize::from(self.len.min(8))]
    }

    /// can-utils' `ID#HEX` notation, e.g. `155#0000303900000000`.
    pub fn parse(s: &str) -> Result<Self, FrameParseError> {
        let bad = |what: String| FrameParseError { text: s.into(), what };
        let (id, hex) = s
            .split_once('#')
            .ok_or_else(|| bad("expected ID#HEX, e.g. 155#0000303900000000".into()))?;
        let id = u16::from_str_radix(id, 16)
            .map_err(|e| bad(format!("`{id}` is not a hex CAN id ({e})")))?;
        if id > 0x7FF {
            return Err(bad(format!("id {id:#x} is not an 11-bit standard id (max 0x7FF)")));
        }
        let hex: String = hex.chars().filter(|c| *c != '.').collect();
        if !hex.len().is_multiple_of(2) || hex.len() > 16 {
            return Err(bad(format!("`{hex}`: expected up to 8 bytes as pairs of hex digits")));
        }
        let mut data = [0u8; 8];
        for (i, pair) in hex.as_bytes().chunks(2).enumerate() {
            let p = std::str::from_utf8(pair).map_err(|e| bad(e.to_string()))?;
            data[i] = u8::from_str_radix(p, 16)
                .map_err(|e| bad(format!("`{p}` is not a hex byte ({e})")))?;
        }
        Ok(Self { id, len: (hex.len() / 2) as u8, data })
    }
}

/// A frame in can-utils notation that could not be read: the text and what was wrong with it.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("frame `{text}`: {what}")]
pub struct FrameParseError {
    pub text: String,
    pub what: String,
}

impl fmt::Display for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:03X}#", self.id)?;
        for b in self.bytes() {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}

impl fmt::Debug for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(self, f)
    }
}

/// Serialised as can-utils text (`155#0000303900000000`).
impl serde::Serialize for CanFrame {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl<'de> serde::Deserialize<'de> for CanFrame {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        CanFrame::parse(&s).map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn can_utils_notation_round_trips() {
        let f = CanFrame::parse("155#0000303900000000").unwrap();
        assert_eq!((f.id, f.data[2], f.data[3], f.len), (0x155, 0x30, 0x39, 8));
        assert_eq!(f.to_string(), "155#0000303900000000");
        assert_eq!(CanFrame::parse("4AF#01").unwrap().len, 1);
        assert!(CanFrame::parse("800#00").unwrap_err().to_string().contains("11-bit"));
        assert!(
            CanFrame::parse("155")
                .unwrap_err()
                .to_string()
                .contains("frame `155`: expected ID#HEX")
        );
        assert!(CanFrame::parse("155#é0").is_err());
        assert!(CanFrame::parse("155#0G").is_err());
        assert!(CanFrame::parse("155#000000000000000000").is_err());
        let json = serde_json::to_string(&f).unwrap();
        assert_eq!(json, "\"155#0000303900000000\"");
        assert_eq!(serde_json::from_str::<CanFrame>(&json).unwrap(), f);
    }
}
