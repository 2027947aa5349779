//! The wire protocol shared by server and clients. Each message is a fixed `#[repr(C)]` header
//! (an iceoryx2 user header, `ZeroCopySend`) and a byte payload holding the variable-length
//! sections back to back, little-endian, in the order the header lists them. Parsing checks
//! every length against the payload before reading, so a malformed or truncated request is
//! answered with an error, never a panic.
//!
//! Zero-copy: the client writes a request's sections straight into its shared-memory loan
//! (`write_calibrate`), the server reads the f32 sections in place as `&[f32]` (`decode_calibrate`)
//! and the handler writes the action straight into the response's loan. What is still copied, and
//! why: the instruction text, into the server's own memory before it is checked as UTF-8 (the
//! sender can still write its loan, and a `&str` that changes after the check is undefined
//! behaviour); a section that is not 4-byte aligned (a payload from a foreign writer), decoded into
//! reused scratch; and the response, once, out of shared memory into the caller's slots (the loan
//! goes back to the server's pool when the client drops it). An f32 value the sender changes while
//! the server computes changes only that sender's answer; the shapes come from the header, which
//! is copied first.

use bas_core::ChunkView;
use bas_gate::{Instruction, Request, VisualFeatures};
use iceoryx2::prelude::ZeroCopySend;

/// "BAS1" little-endian.
pub const MAGIC: u32 = u32::from_le_bytes(*b"BAS1");
/// 2: the instruction text moved behind the f32 sections (version 1 had it second).
pub const PROTOCOL_VERSION: u16 = 2;

pub mod kind {
    pub const CALIBRATE: u16 = 1;
    pub const PROBE: u16 = 2;
    pub const INFO: u16 = 3;
    /// No answer: the client's next request comes at `step`, CLOCK_MONOTONIC nanoseconds
    /// (`Client::prepare`; `monotonic_ns`).
    pub const PREPARE: u16 = 4;
}

/// CLOCK_MONOTONIC in nanoseconds: one clock for every process on the machine, so a client can
/// say when its request comes and the server need not time the hint by when it woke to take it.
pub fn monotonic_ns() -> u64 {
    let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec to the valid pointer it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut t) };
    u64::try_from(t.tv_sec).unwrap_or(0) * 1_000_000_000 + u64::try_from(t.tv_nsec).unwrap_or(0)
}

/// Response status codes.
pub mod status {
    pub const OK: u16 = 0;
    pub const BAD_VERSION: u16 = 1;
    pub const BAD_KIND: u16 = 2;
    pub const BAD_REQUEST: u16 = 3;
    pub const TOO_LARGE: u16 = 4;
    pub const TRUNCATED: u16 = 5;
    pub const INTERNAL: u16 = 6;

    pub fn name(code: u16) -> &'static str {
        match code {
            OK => "ok",
            BAD_VERSION => "unsupported protocol version",
            BAD_KIND => "unknown request kind",
            BAD_REQUEST => "invalid request",
            TOO_LARGE => "request too large",
            TRUNCATED => "truncated request",
            INTERNAL => "internal error",
            _ => "unknown status",
        }
    }
}

/// Mode codes on the wire (bas_gate::Mode).
pub fn mode_code(m: bas_gate::Mode) -> u32 {
    match m {
        bas_gate::Mode::Frozen => 0,
        bas_gate::Mode::Core => 1,
        bas_gate::Mode::Random => 2,
        bas_gate::Mode::Pres => 3,
        bas_gate::Mode::Full => 4,
        bas_gate::Mode::RandomPerRow => 5,
    }
}

pub fn mode_from_code(c: u32) -> Option<bas_gate::Mode> {
    bas_gate::calibrator::MODES.into_iter().find(|m| mode_code(*m) == c)
}

/// Sections of a calibrate request payload, in payload order. Lengths are in bytes. Every f32
/// section comes before the text, so in a payload that starts 8-byte aligned (the services ask
/// iceoryx2 for that) each of them starts 4-byte aligned and the server reads it in place.
pub mod section {
    pub const BASE: usize = 0;
    pub const FEATURES: usize = 1;
    pub const PROBE_ACTION: usize = 2;
    pub const MID: usize = 3;
    pub const LATE: usize = 4;
    pub const PROBE_MID: usize = 5;
    pub const PROBE_LATE: usize = 6;
    pub const INSTRUCTION: usize = 7;
    /// Probe request: RGB image, mask (u8 per pixel or u32 ids per pixel), ids to keep (u32).
    pub const IMAGE: usize = 0;
    pub const MASK: usize = 1;
    pub const KEEP_IDS: usize = 2;
    pub const COUNT: usize = 8;
}

pub mod mask_kind {
    pub const NONE: u32 = 0;
    pub const BINARY: u32 = 1;
    pub const IDS: u32 = 2;
}

#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("bas_RequestHeader_v2")]
#[repr(C)]
pub struct RequestHeader {
    pub magic: u32,
    pub version: u16,
    pub kind: u16,
    pub request_id: u64,
    /// `mode_code` of the mode (calibrate).
    pub mode: u32,
    /// Probe attenuation: 0 = the default canonicaliser, 1 = the reference preset.
    pub attenuation: u32,
    pub step: u64,
    pub chunk_index: u64,
    /// The episode's seed (calibrate; 0: none): the random-residual control's draws depend on it.
    pub episode_seed: u64,
    /// Base chunk shape (calibrate) or image size (probe).
    pub rows: u32,
    pub cols: u32,
    pub mask_kind: u32,
    pub _reserved: u32,
    /// Byte length of each payload section (see `section`).
    pub sections: [u32; section::COUNT],
}

impl Default for RequestHeader {
    fn default() -> Self {
        Self {
            magic: MAGIC,
            version: PROTOCOL_VERSION,
            kind: 0,
            request_id: 0,
            mode: 0,
            attenuation: 0,
            step: 0,
            chunk_index: 0,
            episode_seed: 0,
            rows: 0,
            cols: 0,
            mask_kind: 0,
            _reserved: 0,
            sections: [0; section::COUNT],
        }
    }
}

/// The trace of a calibrated chunk, fixed-size so it needs no parsing.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("bas_WireTrace_v2")]
#[repr(C)]
pub struct WireTrace {
    pub mode: u32,
    pub probe_used: u32,
    pub tau: f32,
    pub fusion_weight: f32,
    /// phase, visual, semantic, action
    pub factors: [f32; 4],
    /// visual, semantic, action
    pub gaps: [f32; 3],
    pub residual_norm: f32,
    pub residual_scale: f32,
    /// Server-side stage times in microseconds.
    pub calibration_us: f32,
    pub gate_fusion_us: f32,
    /// From taking the request to sending the response, on the server.
    pub server_us: f32,
    /// 1: z(x) was all zero (no known word in the instruction).
    pub instruction_unknown: u32,
}

impl From<&bas_gate::Trace> for WireTrace {
    fn from(t: &bas_gate::Trace) -> Self {
        let f = t.factors.unwrap_or_default();
        let g = t.gaps.unwrap_or_default();
        Self {
            mode: mode_code(t.mode),
            probe_used: u32::from(t.probe_used),
            tau: t.tau,
            fusion_weight: t.fusion_weight,
            factors: [f.phase, f.visual, f.semantic, f.action],
            gaps: [g.visual, g.semantic, g.action],
            residual_norm: t.residual_norm,
            residual_scale: t.residual_scale,
            calibration_us: (t.timing_ms.calibration * 1e3) as f32,
            gate_fusion_us: (t.timing_ms.gate_fusion * 1e3) as f32,
            server_us: (t.timing_ms.end_to_end * 1e3) as f32,
            instruction_unknown: u32::from(t.instruction_unknown),
        }
    }
}

impl WireTrace {
    /// The trace as the in-process calibrator gives it (the request's step, chunk index and
    /// episode seed are not in the response: the caller knows them). Server-side times in ms.
    pub fn to_trace(
        &self,
        step: u64,
        chunk_index: u64,
        episode_seed: u64,
    ) -> Option<bas_gate::Trace> {
        let [phase, visual, semantic, action] = self.factors;
        let [gv, gs, ga] = self.gaps;
        let probe_used = self.probe_used != 0;
        Some(bas_gate::Trace {
            mode: mode_from_code(self.mode)?,
            step,
            chunk_index,
            episode_seed,
            probe_used,
            fusion_weight: self.fusion_weight,
            tau: self.tau,
            factors: probe_used.then_some(bas_gate::GateFactors {
                phase,
                visual,
                semantic,
                action,
            }),
            gaps: probe_used.then_some(bas_gate::Gaps { visual: gv, semantic: gs, action: ga }),
            residual_norm: self.residual_norm,
            residual_scale: self.residual_scale,
            instruction_unknown: self.instruction_unknown != 0,
            timing_ms: bas_gate::calibrator::Timing {
                calibration: f64::from(self.calibration_us) * 1e-3,
                gate_fusion: f64::from(self.gate_fusion_us) * 1e-3,
                end_to_end: f64::from(self.server_us) * 1e-3,
                ..Default::default()
            },
        })
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("bas_ResponseHeader_v2")]
#[repr(C)]
pub struct ResponseHeader {
    pub magic: u32,
    pub version: u16,
    pub kind: u16,
    pub status: u16,
    pub _reserved: [u16; 3],
    pub request_id: u64,
    /// Shape of the returned action (calibrate) or image (probe).
    pub rows: u32,
    pub cols: u32,
    pub trace: WireTrace,
}

/// A failure to read a message, with the status it maps to.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct WireError {
    pub status: u16,
    pub message: String,
}

impl WireError {
    pub fn new(status: u16, message: impl Into<String>) -> Self {
        Self { status, message: message.into() }
    }
}

/// The payload split into its sections after every length was checked.
pub fn split_sections<'a>(
    sections: &[u32; section::COUNT],
    payload: &'a [u8],
) -> Result<[&'a [u8]; section::COUNT], WireError> {
    let total: u64 = sections.iter().map(|&s| u64::from(s)).sum();
    if total != payload.len() as u64 {
        let st = if total > payload.len() as u64 { status::TRUNCATED } else { status::BAD_REQUEST };
        return Err(WireError::new(
            st,
            format!("header announces {total} payload bytes, the payload has {}", payload.len()),
        ));
    }
    let mut out: [&[u8]; section::COUNT] = [&[]; section::COUNT];
    let mut at = 0usize;
    for (k, &len) in sections.iter().enumerate() {
        out[k] = &payload[at..at + len as usize];
        at += len as usize;
    }
    Ok(out)
}

/// u32 values of a section (little-endian); `what` names it in errors.
pub fn u32s(what: &str, bytes: &[u8]) -> Result<Vec<u32>, WireError> {
    if !bytes.len().is_multiple_of(4) {
        return Err(WireError::new(
            status::BAD_REQUEST,
            format!("{what}: {} bytes is not a whole number of u32 values", bytes.len()),
        ));
    }
    Ok(bytes.chunks_exact(4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
}

/// Appends f32 values little-endian.
pub fn put_f32s(out: &mut Vec<u8>, xs: &[f32]) {
    out.reserve(xs.len() * 4);
    for x in xs {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

/// Writes f32 values little-endian into `dst` (exactly `4 * xs.len()` bytes).
pub fn write_f32s(dst: &mut [u8], xs: &[f32]) {
    debug_assert_eq!(dst.len(), xs.len() * 4);
    for (d, x) in dst.chunks_exact_mut(4).zip(xs) {
        d.copy_from_slice(&x.to_le_bytes());
    }
}

/// Reads little-endian f32 values into `out` (exactly `bytes.len() / 4` slots).
pub fn read_f32s(bytes: &[u8], out: &mut [f32]) {
    debug_assert_eq!(bytes.len(), out.len() * 4);
    for (o, b) in out.iter_mut().zip(bytes.chunks_exact(4)) {
        *o = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    }
}

/// The f32 sections of a calibrate request in payload order, then the text.
fn calibrate_sections<'r>(req: &Request<'r>) -> ([&'r [f32]; 7], &'r str) {
    let (text, features) = match req.instruction {
        Some(Instruction::Text(t)) => (t, &[][..]),
        Some(Instruction::Features(f)) => ("", f),
        None => ("", &[][..]),
    };
    let v = req.visual;
    let f32s = [
        req.base.as_slice(),
        features,
        req.probe_action.map_or(&[][..], |c| c.as_slice()),
        v.map_or(&[][..], |v| v.mid),
        v.map_or(&[][..], |v| v.late),
        v.map_or(&[][..], |v| v.probe_mid),
        v.map_or(&[][..], |v| v.probe_late),
    ];
    (f32s, text)
}

/// The header of a calibrate request (its id left 0 for the client to set) and its payload's
/// size in bytes, for the loan `write_calibrate` then fills. A section over 4 GiB is refused.
pub fn calibrate_header(req: &Request<'_>) -> Result<(RequestHeader, usize), WireError> {
    let mut h = RequestHeader {
        kind: kind::CALIBRATE,
        mode: mode_code(req.mode),
        step: req.step,
        chunk_index: req.chunk_index,
        episode_seed: req.episode_seed,
        ..Default::default()
    };
    let too_big = |what: &str| {
        WireError::new(status::TOO_LARGE, format!("{what} does not fit the wire's 32-bit sizes"))
    };
    h.rows = u32::try_from(req.base.horizon()).map_err(|_| too_big("the chunk's horizon"))?;
    h.cols = u32::try_from(req.base.dim()).map_err(|_| too_big("the chunk's action dim"))?;
    let (f32s, text) = calibrate_sections(req);
    let mut total = 0usize;
    for (k, xs) in f32s.iter().enumerate() {
        let bytes = xs.len().checked_mul(4).ok_or_else(|| too_big("a section"))?;
        h.sections[k] = u32::try_from(bytes).map_err(|_| too_big("a section"))?;
        total = total.checked_add(bytes).ok_or_else(|| too_big("the request"))?;
    }
    h.sections[section::INSTRUCTION] =
        u32::try_from(text.len()).map_err(|_| too_big("the instruction"))?;
    let total = total.checked_add(text.len()).ok_or_else(|| too_big("the request"))?;
    Ok((h, total))
}

/// Writes a calibrate request's payload into `dst`, of the size `calibrate_header` gave: the
/// client's shared-memory loan.
pub fn write_calibrate(req: &Request<'_>, dst: &mut [u8]) {
    let (f32s, text) = calibrate_sections(req);
    let mut at = 0;
    for xs in f32s {
        write_f32s(&mut dst[at..at + xs.len() * 4], xs);
        at += xs.len() * 4;
    }
    dst[at..at + text.len()].copy_from_slice(text.as_bytes());
}

/// Owned memory the server reuses while reading a calibrate request: the instruction text, copied
/// before it is checked, and the f32 sections a foreign writer did not align.
#[derive(Default)]
pub struct DecodeScratch {
    text: Vec<u8>,
    f32s: [Vec<f32>; 7],
    /// f32 sections read by copying since this scratch was made (0 when every request came from
    /// a bas client through shared memory).
    pub copied_sections: u64,
}

/// A calibrate request read off the wire: the f32 sections borrowed in place from the payload
/// (copied into `scratch` only when misaligned), the text copied into `scratch` first. Every
/// section is checked against the header before it is read.
pub fn decode_calibrate<'p>(
    h: &RequestHeader,
    payload: &'p [u8],
    scratch: &'p mut DecodeScratch,
) -> Result<Request<'p>, WireError> {
    let bad = |m: String| WireError::new(status::BAD_REQUEST, m);
    let mode = mode_from_code(h.mode).ok_or_else(|| {
        bad(format!(
            "mode code {} is unknown, expected 0..=5 (frozen, core, random, pres, full, random_per_row)",
            h.mode
        ))
    })?;
    let s = split_sections(&h.sections, payload)?;
    let (rows, cols) = (h.rows as usize, h.cols as usize);
    let DecodeScratch { text, f32s: [b, f, p, m, l, pm, pl], copied_sections } = scratch;
    let mut view = |what: &str, k: usize, fallback: &'p mut Vec<f32>| {
        let (v, copied) = f32_view(what, s[k], fallback)?;
        *copied_sections += u64::from(copied);
        Ok::<_, WireError>(v)
    };
    let base = view("base action", section::BASE, b)?;
    if rows == 0 || cols == 0 || Some(base.len()) != rows.checked_mul(cols) {
        return Err(bad(format!(
            "base action: header says {rows} x {cols}, payload holds {} values",
            base.len()
        )));
    }
    let base = ChunkView::new(rows, cols, base).map_err(|e| bad(e.to_string()))?;
    let features = view("instruction features", section::FEATURES, f)?;
    let instruction = match (s[section::INSTRUCTION].is_empty(), features.is_empty()) {
        (false, false) => {
            return Err(bad("send either the instruction text or its features, not both".into()));
        }
        (false, true) => {
            // Copied first: the sender can still write its loan after the check.
            text.clear();
            text.extend_from_slice(s[section::INSTRUCTION]);
            let t = std::str::from_utf8(text)
                .map_err(|e| bad(format!("instruction is not UTF-8: {e}")))?;
            Some(Instruction::Text(t))
        }
        (true, false) => Some(Instruction::Features(features)),
        (true, true) => None,
    };
    let probe = view("probe action", section::PROBE_ACTION, p)?;
    let probe_action = if probe.is_empty() {
        None
    } else {
        if probe.len() != base.as_slice().len() {
            return Err(bad(format!(
                "probe action holds {} values, expected {rows} x {cols} (the base chunk's shape)",
                probe.len()
            )));
        }
        Some(ChunkView::new(rows, cols, probe).map_err(|e| bad(format!("probe action: {e}")))?)
    };
    let vis = [
        view("mid features", section::MID, m)?,
        view("late features", section::LATE, l)?,
        view("probe mid features", section::PROBE_MID, pm)?,
        view("probe late features", section::PROBE_LATE, pl)?,
    ];
    let visual = vis.iter().all(|v| !v.is_empty()).then(|| VisualFeatures {
        mid: vis[0],
        late: vis[1],
        probe_mid: vis[2],
        probe_late: vis[3],
    });
    Ok(Request {
        mode,
        step: h.step,
        chunk_index: h.chunk_index,
        episode_seed: h.episode_seed,
        base,
        instruction,
        probe_action,
        visual,
    })
}

/// A section's f32 values: borrowed in place when the bytes are 4-byte aligned (and the machine
/// little-endian, as the wire is), else decoded into `fallback`; the flag says it was copied.
fn f32_view<'p>(
    what: &str,
    bytes: &'p [u8],
    fallback: &'p mut Vec<f32>,
) -> Result<(&'p [f32], bool), WireError> {
    if !bytes.len().is_multiple_of(4) {
        return Err(WireError::new(
            status::BAD_REQUEST,
            format!("{what}: {} bytes is not a whole number of f32 values", bytes.len()),
        ));
    }
    if cfg!(target_endian = "little")
        && let Ok(v) = bytemuck::try_cast_slice::<u8, f32>(bytes)
    {
        return Ok((v, false));
    }
    fallback.clear();
    fallback.resize(bytes.len() / 4, 0.0);
    read_f32s(bytes, fallback);
    Ok((fallback, !bytes.is_empty()))
}

/// Checks magic and version of a request header.
pub fn check_request_header(h: &RequestHeader) -> Result<(), WireError> {
    if h.magic != MAGIC {
        return Err(WireError::new(
            status::BAD_VERSION,
            format!("bad magic {:#010x}: not a bas request (expected {MAGIC:#010x})", h.magic),
        ));
    }
    if h.version != PROTOCOL_VERSION {
        return Err(WireError::new(
            status::BAD_VERSION,
            format!(
                "protocol version {} is not supported, this server speaks {PROTOCOL_VERSION}",
                h.version
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use bas_core::ActionChunk;
    use bas_gate::Mode;

    #[test]
    fn a_trace_survives_the_wire() {
        let t = bas_gate::Trace {
            mode: bas_gate::Mode::Full,
            step: 40,
            chunk_index: 4,
            episode_seed: 9,
            probe_used: true,
            fusion_weight: 0.125,
            tau: 0.5,
            factors: Some(bas_gate::GateFactors {
                phase: 1.0,
                visual: 0.75,
                semantic: 0.5,
                action: 0.25,
            }),
            gaps: Some(bas_gate::Gaps { visual: 0.1, semantic: 0.2, action: 0.3 }),
            residual_norm: 1.5,
            residual_scale: 1.0,
            instruction_unknown: true,
            timing_ms: bas_gate::calibrator::Timing {
                calibration: 0.004,
                gate_fusion: 0.001,
                end_to_end: 0.008,
                ..Default::default()
            },
        };
        let back = WireTrace::from(&t).to_trace(40, 4, 9).unwrap();
        assert_eq!(
            (back.mode, back.step, back.chunk_index, back.probe_used, back.fusion_weight, back.tau),
            (t.mode, 40, 4, true, 0.125, 0.5)
        );
        assert_eq!(
            (back.factors, back.gaps, back.residual_norm, back.instruction_unknown),
            (t.factors, t.gaps, 1.5, true)
        );
        assert!(
            (back.timing_ms.calibration - 0.004).abs() < 1e-6
                && (back.timing_ms.end_to_end - 0.008).abs() < 1e-6
        );
        let core = bas_gate::Trace {
            mode: bas_gate::Mode::Core,
            probe_used: false,
            factors: None,
            gaps: None,
            ..t
        };
        let back = WireTrace::from(&core).to_trace(0, 0, 0).unwrap();
        assert_eq!((back.mode, back.factors, back.gaps), (bas_gate::Mode::Core, None, None));
        assert!(WireTrace { mode: 99, ..WireTrace::from(&core) }.to_trace(0, 0, 0).is_none());
    }

    /// A payload as a bas client's loan holds it: 8-byte aligned.
    fn encode(req: &Request<'_>) -> (RequestHeader, Vec<u64>) {
        let (h, len) = calibrate_header(req).unwrap();
        let mut words = vec![0u64; len.div_ceil(8)];
        write_calibrate(req, &mut bytemuck::cast_slice_mut(&mut words)[..len]);
        (h, words)
    }

    fn bytes(words: &[u64], len: usize) -> &[u8] {
        &bytemuck::cast_slice(words)[..len]
    }

    fn inside(part: &[f32], whole: &[u8]) -> bool {
        let (p, w) = (part.as_ptr() as usize, whole.as_ptr() as usize);
        p >= w && p < w + whole.len()
    }

    #[test]
    fn a_calibrate_request_survives_the_wire() {
        let base = ActionChunk::new(2, 3, vec![0.5, -1.0, 2.0, 0.25, 0.0, -0.75]).unwrap();
        let probe = ActionChunk::new(2, 3, vec![0.1; 6]).unwrap();
        let (mid, late, pmid, plate) = (vec![1.0f32; 4], vec![2.0; 5], vec![3.0; 4], vec![4.0; 5]);
        let visual =
            VisualFeatures { mid: &mid, late: &late, probe_mid: &pmid, probe_late: &plate };
        let mut scratch = DecodeScratch::default();
        for instruction in [
            Some(Instruction::Text("pick up the milk")),
            Some(Instruction::Features(&[0.5, 0.25][..])),
            None,
        ] {
            let req = Request {
                mode: Mode::Full,
                step: 40,
                chunk_index: 4,
                episode_seed: 9,
                base: base.view(),
                instruction,
                probe_action: Some(probe.view()),
                visual: Some(visual),
            };
            let (h, words) = encode(&req);
            let len = h.sections.iter().map(|&s| s as usize).sum();
            let payload = bytes(&words, len);
            let back = decode_calibrate(&h, payload, &mut scratch).unwrap();
            assert_eq!(
                (back.mode, back.step, back.chunk_index, back.episode_seed),
                (Mode::Full, 40, 4, 9)
            );
            assert_eq!(back.base, base.view());
            assert_eq!(back.probe_action, Some(probe.view()));
            let v = back.visual.unwrap();
            assert_eq!(
                (v.mid, v.late, v.probe_mid, v.probe_late),
                (&mid[..], &late[..], &pmid[..], &plate[..])
            );
            // Read in place: every f32 section points into the payload itself.
            assert!(inside(back.base.as_slice(), payload) && inside(v.probe_late, payload));
            match (instruction, back.instruction) {
                (Some(Instruction::Text(a)), Some(Instruction::Text(b))) => {
                    assert_eq!(a, b);
                    // The text is the server's copy, not the sender's memory.
                    let (p, w) = (b.as_ptr() as usize, payload.as_ptr() as usize);
                    assert!(p < w || p >= w + payload.len(), "the text was read in place");
                }
                (Some(Instruction::Features(a)), Some(Instruction::Features(b))) => {
                    assert_eq!(a, b);
                    assert!(inside(b, payload));
                }
                (None, None) => {}
                (a, b) => panic!("{a:?} came back as {b:?}"),
            }
        }
        assert_eq!(scratch.copied_sections, 0);
        // Without a probe or visual features, those sections are empty and decode to None.
        let (h, words) = encode(&Request::core(&base, "x"));
        let payload = bytes(&words, 25);
        let d = decode_calibrate(&h, payload, &mut scratch).unwrap();
        assert!(d.probe_action.is_none() && d.visual.is_none());
        // A header whose shape disagrees with the payload is refused, naming both.
        let wrong = RequestHeader { rows: 3, ..h };
        let e = decode_calibrate(&wrong, payload, &mut scratch).err().unwrap();
        assert!(e.message.contains("header says 3 x 3, payload holds 6 values"), "{}", e.message);
        // So is a shape whose product overflows.
        let wrong = RequestHeader { rows: u32::MAX, cols: u32::MAX, ..h };
        assert!(decode_calibrate(&wrong, payload, &mut scratch).is_err());
    }

    #[test]
    fn a_misaligned_payload_is_read_by_copying() {
        let base = ActionChunk::new(1, 3, vec![0.5, -1.0, 2.0]).unwrap();
        let (h, words) = encode(&Request::core(&base, "lift"));
        // The same bytes one byte further on: no f32 section is aligned any more.
        let mut shifted = vec![0u8; 17];
        shifted[1..].copy_from_slice(bytes(&words, 16));
        let mut scratch = DecodeScratch::default();
        let d = decode_calibrate(&h, &shifted[1..], &mut scratch).unwrap();
        assert_eq!(d.base, base.view());
        assert!(!inside(d.base.as_slice(), &shifted));
        assert!(matches!(d.instruction, Some(Instruction::Text("lift"))));
        assert_eq!(scratch.copied_sections, 1); // the base; empty sections cost nothing
    }

    #[test]
    fn sections_are_checked_before_reading() {
        let mut s = [0u32; section::COUNT];
        s[0] = 8;
        s[1] = 3;
        let payload = [1u8; 11];
        let parts = split_sections(&s, &payload).unwrap();
        assert_eq!((parts[0].len(), parts[1].len()), (8, 3));
        let e = split_sections(&s, &payload[..10]).unwrap_err();
        assert_eq!(e.status, status::TRUNCATED);
        let e = split_sections(&s, &[0u8; 12]).unwrap_err();
        assert_eq!(e.status, status::BAD_REQUEST);
        // Lengths that overflow 32 bits when summed are still caught.
        let huge = [u32::MAX; section::COUNT];
        assert_eq!(split_sections(&huge, &payload).unwrap_err().status, status::TRUNCATED);
    }

    #[test]
    fn numbers_round_trip_and_bad_lengths_are_named() {
        let mut b = Vec::new();
        put_f32s(&mut b, &[1.5, -2.0]);
        let mut back = [0f32; 2];
        read_f32s(&b, &mut back);
        assert_eq!(back, [1.5, -2.0]);
        let mut fallback = Vec::new();
        let e = f32_view("base", &b[..7], &mut fallback).unwrap_err();
        assert!(e.message.contains("base: 7 bytes"), "{}", e.message);
        assert!(
            check_request_header(&RequestHeader { version: 9, ..Default::default() })
                .unwrap_err()
                .message
                .contains("version 9")
        );
        assert!(check_request_header(&RequestHeader { magic: 1, ..Default::default() }).is_err());
        for m in bas_gate::calibrator::MODES {
            assert_eq!(mode_from_code(mode_code(m)), Some(m));
        }
    }
}
