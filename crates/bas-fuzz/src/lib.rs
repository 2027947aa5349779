#![doc = include_str!("../README.md")]

use bas_core::checkpoint::Checkpoint;
use bas_core::records::{RecordSet, Split};
use bas_gate::{Calibrator, GateConfig, Mode, Probe, ProbeMask};
use bas_piper::CanFrame;
use bas_piper::codec::{Codec, FirmwareProfile, Message};
use bas_service::handler::{Handler, ServerInfo};
use bas_service::msgpack_numpy as mnp;
use bas_service::proxy::{calibrated_response, observation_prompt};
use bas_service::wire::{self, RequestHeader, kind, section, status};
use std::path::Path;
use std::sync::{Mutex, OnceLock};

mod conversation;
pub use conversation::proxy_conversation;

/// The target names, in the order of `TARGETS`.
pub const NAMES: [&str; 7] = [
    "request",
    "probe_size",
    "can_frame",
    "records",
    "checkpoint",
    "proxy_msgpack",
    "proxy_conversation",
];

/// Each target's body, by name.
pub const TARGETS: [fn(&[u8]); 7] =
    [request, probe_size, can_frame, records, checkpoint, proxy_msgpack, proxy_conversation];

/// The default checkpoint, embedded so no iteration reads a file.
const CHECKPOINT_JSON: &[u8] = include_bytes!("../../../assets/default-checkpoint/calibrator.json");
const CHECKPOINT_WEIGHTS: &[u8] =
    include_bytes!("../../../assets/default-checkpoint/calibrator.safetensors");
/// The largest payload the fuzzed server accepts (`bas serve`'s limit is larger; the limit's
/// check is what is fuzzed, not its value).
const MAX_REQUEST_BYTES: usize = 1 << 16;

fn calibrator() -> Calibrator {
    let ckpt = Checkpoint::from_bytes(CHECKPOINT_JSON, CHECKPOINT_WEIGHTS, Path::new("embedded"))
        .expect("the default checkpoint loads");
    Calibrator::new(ckpt, None, GateConfig::default()).expect("the default checkpoint calibrates")
}

/// One handler per process: requests do not depend on each other, and a handler left in a bad
/// state by one request is what `request` checks for with its next good one.
fn handler() -> &'static Mutex<Handler> {
    static H: OnceLock<Mutex<Handler>> = OnceLock::new();
    H.get_or_init(|| {
        let info = ServerInfo {
            protocol_version: wire::PROTOCOL_VERSION,
            service: "fuzz".into(),
            checkpoint: serde_json::json!({}),
            modes: vec!["frozen", "core", "random"],
            gate: GateConfig::default(),
            max_clients: 1,
            max_request_bytes: MAX_REQUEST_BYTES,
            wait: "spin".into(),
            bas_version: "fuzz",
        };
        Mutex::new(Handler::new(std::sync::Arc::new(calibrator()), info))
    })
}

/// Bytes of a `RequestHeader`, its fields little-endian in declaration order.
pub const HEADER_BYTES: usize = 96;

/// The header whose bytes start `data` (zero-padded when shorter), and the payload after it.
pub fn split_request(data: &[u8]) -> (RequestHeader, &[u8]) {
    let mut b = [0u8; HEADER_BYTES];
    let n = data.len().min(HEADER_BYTES);
    b[..n].copy_from_slice(&data[..n]);
    let mut at = 0;
    let mut take = |len: usize| {
        let mut v = [0u8; 8];
        v[..len].copy_from_slice(&b[at..at + len]);
        at += len;
        u64::from_le_bytes(v)
    };
    let mut h = RequestHeader {
        magic: take(4) as u32,
        version: take(2) as u16,
        kind: take(2) as u16,
        request_id: take(8),
        mode: take(4) as u32,
        attenuation: take(4) as u32,
        step: take(8),
        chunk_index: take(8),
        episode_seed: take(8),
        rows: take(4) as u32,
        cols: take(4) as u32,
        mask_kind: take(4) as u32,
        _reserved: take(4) as u32,
        sections: [0; section::COUNT],
    };
    for s in h.sections.iter_mut() {
        *s = take(4) as u32;
    }
    (h, &data[n..])
}

/// The inverse of `split_request` (seeds for the corpus).
pub fn request_bytes(h: &RequestHeader, payload: &[u8]) -> Vec<u8> {
    let mut b = Vec::with_capacity(HEADER_BYTES + payload.len());
    b.extend_from_slice(&h.magic.to_le_bytes());
    b.extend_from_slice(&h.version.to_le_bytes());
    b.extend_from_slice(&h.kind.to_le_bytes());
    b.extend_from_slice(&h.request_id.to_le_bytes());
    b.extend_from_slice(&h.mode.to_le_bytes());
    b.extend_from_slice(&h.attenuation.to_le_bytes());
    b.extend_from_slice(&h.step.to_le_bytes());
    b.extend_from_slice(&h.chunk_index.to_le_bytes());
    b.extend_from_slice(&h.episode_seed.to_le_bytes());
    for v in [h.rows, h.cols, h.mask_kind, h._reserved] {
        b.extend_from_slice(&v.to_le_bytes());
    }
    for s in h.sections {
        b.extend_from_slice(&s.to_le_bytes());
    }
    b.extend_from_slice(payload);
    b
}

/// A well-formed core request for the default checkpoint (10 x 7, text instruction).
pub fn good_calibrate() -> (RequestHeader, Vec<u8>) {
    let base: Vec<f32> = (0..70).map(|i| (i as f32 * 0.1).sin()).collect();
    let mut payload = Vec::new();
    wire::put_f32s(&mut payload, &base);
    let text = b"pick up the milk and place it in the basket";
    payload.extend_from_slice(text);
    let mut h = RequestHeader {
        kind: kind::CALIBRATE,
        mode: wire::mode_code(Mode::Core),
        rows: 10,
        cols: 7,
        ..Default::default()
    };
    h.sections[section::BASE] = 280;
    h.sections[section::INSTRUCTION] = text.len() as u32;
    (h, payload)
}

/// `request`: any request is answered (never status INTERNAL, which is a caught panic), every
/// refusal carries a message, and the next good request is still answered.
pub fn request(data: &[u8]) {
    let (st, out) = answer(data);
    assert_ne!(st, status::INTERNAL, "a panic was caught: {}", String::from_utf8_lossy(&out));
    if st != status::OK {
        assert!(!out.is_empty(), "status {st} without a message");
    }
    let (g, p) = good_calibrate();
    let (next, out) = answer(&request_bytes(&g, &p));
    assert_eq!(next, status::OK, "the next good request: {}", String::from_utf8_lossy(&out));
}

/// The status and response payload of a request (`split_request`) from the fuzzed server.
pub fn answer(data: &[u8]) -> (u16, Vec<u8>) {
    let (h, payload) = split_request(data);
    let mut hd = handler().lock().unwrap_or_else(|p| p.into_inner());
    let mut out = Vec::new();
    let r = hd.handle(&h, payload, &mut out);
    (r.status, out)
}

/// `probe_size`: width and height (u32 each, any value) then a mask selector, then the image.
/// A probe succeeds exactly when the image holds width x height x 3 bytes (and the mask one
/// entry per pixel), its view has the image's size, and nothing larger than the input is made.
pub fn probe_size(data: &[u8]) {
    if data.len() < 9 {
        return;
    }
    let w = u32::from_le_bytes(data[0..4].try_into().expect("4 bytes")) as usize;
    let h = u32::from_le_bytes(data[4..8].try_into().expect("4 bytes")) as usize;
    let selector = data[8];
    let rest = &data[9..];
    let fits = w.checked_mul(h).and_then(|n| n.checked_mul(3)).filter(|&b| b > 0);
    // The image is the first width x height x 3 bytes when they are there; the mask the rest.
    let (rgb, mask_bytes) = match fits {
        Some(b) if b <= rest.len() => rest.split_at(b),
        _ => (rest, &[][..]),
    };
    let ids: Vec<u32> = mask_bytes
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect();
    let keep = [ids.first().copied().unwrap_or(0)];
    let mask = match selector % 3 {
        0 => ProbeMask::None,
        1 => ProbeMask::Binary(mask_bytes),
        _ => ProbeMask::Ids { ids: &ids, keep: &keep },
    };
    let pixels = w.checked_mul(h);
    let mask_fits = match mask {
        ProbeMask::None => true,
        ProbeMask::Binary(m) => Some(m.len()) == pixels,
        ProbeMask::Ids { ids, .. } => Some(ids.len()) == pixels,
    };
    let probe = if selector & 0x80 == 0 {
        Probe::default()
    } else {
        Probe::new(bas_gate::BackgroundAttenuation::reference())
    };
    match probe.apply(rgb, w, h, mask) {
        Ok(view) => {
            assert_eq!(Some(rgb.len()), fits, "a {w} x {h} probe accepted {} bytes", rgb.len());
            assert!(mask_fits, "a {w} x {h} probe accepted a mask of the wrong size");
            assert_eq!(view.len(), rgb.len(), "the view's size");
        }
        Err(e) => {
            assert!(
                Some(rgb.len()) != fits || !mask_fits,
                "a {w} x {h} probe with a fitting image and mask was refused: {e}"
            );
            assert!(!e.to_string().is_empty());
        }
    }
}

/// `can_frame`: one byte picks the firmware profile and id offset, then id (u16), length and
/// eight data bytes; the rest is a frame as text. Whatever decodes prints and serialises, and a
/// message the codec encodes again decodes to itself.
pub fn can_frame(data: &[u8]) {
    if data.len() < 12 {
        return;
    }
    let versions = ["S-V1.6-3", "S-V1.7-4", "S-V1.8-2"];
    let codec = Codec {
        offset: [0u16, 0x10, 0x20][usize::from(data[0] / 3 % 3)],
        firmware: FirmwareProfile::from_version(versions[usize::from(data[0] % 3)])
            .expect("a known version"),
    };
    let f = CanFrame {
        id: u16::from_le_bytes([data[1], data[2]]),
        len: data[3],
        data: data[4..12].try_into().expect("8 bytes"),
    };
    if let Ok(m) = codec.decode(&f) {
        assert!(!format!("{m:?}").is_empty());
        serde_json::to_string(&m).expect("a decoded message serialises");
        // 0x4AF carries the host's version request and the arm's reply chunks on one id, so a
        // chunk that reads 01 00 .. 00 is the request on the wire whichever way it went.
        let request_like = m == Message::FirmwareChunk([1, 0, 0, 0, 0, 0, 0, 0]);
        if let Ok(again) = codec.encode(&m)
            && !request_like
        {
            assert_eq!(codec.decode(&again).ok(), Some(m), "{f:?} re-encoded as {again:?}");
        }
    }
    if let Ok(text) = std::str::from_utf8(&data[12..])
        && let Err(e) = CanFrame::parse(text)
    {
        assert!(!e.to_string().is_empty());
    }
}

/// `records`: a records file loads or is refused with a message; what loads can be split and
/// named, as `bas records check` and `bas train` do.
pub fn records(data: &[u8]) {
    match RecordSet::from_json_bytes(data) {
        Ok(set) => {
            let _ = set.action_space(None);
            let n = set.split(Split::Train).len() + set.split(Split::Val).len();
            assert!(n <= set.records.len());
        }
        Err(e) => assert!(!e.to_string().is_empty()),
    }
}

/// The split used by `checkpoint` and `proxy_msgpack`: a u16 length, that many bytes, the rest.
pub fn two_parts(data: &[u8]) -> Option<(&[u8], &[u8])> {
    let n = usize::from(u16::from_le_bytes([*data.first()?, *data.get(1)?]));
    let rest = &data[2..];
    (n <= rest.len()).then(|| rest.split_at(n))
}

/// The inverse of `two_parts` (seeds for the corpus).
pub fn two_parts_bytes(first: &[u8], second: &[u8]) -> Vec<u8> {
    let n = u16::try_from(first.len()).expect("a first part under 64 KiB");
    [&n.to_le_bytes()[..], first, second].concat()
}

/// `checkpoint`: `calibrator.json` and `calibrator.safetensors` (`two_parts`) load or are
/// refused with a message; one that loads either makes a calibrator that answers a chunk of its
/// own shape or is refused by it with a message.
pub fn checkpoint(data: &[u8]) {
    let Some((json, weights)) = two_parts(data) else { return };
    let ckpt = match Checkpoint::from_bytes(json, weights, Path::new("fuzzed")) {
        Ok(c) => c,
        Err(e) => return assert!(!e.to_string().is_empty()),
    };
    let (rows, dim) = (4, ckpt.meta.action_dim);
    if dim == 0 || dim > 64 {
        return;
    }
    match Calibrator::new(ckpt, None, GateConfig::default()) {
        Ok(cal) => {
            let base = bas_core::ActionChunk::new(rows, dim, vec![0.1; rows * dim])
                .expect("a chunk of the checkpoint's shape");
            let r = cal.calibrate(&bas_gate::Request {
                mode: Mode::Core,
                step: 0,
                chunk_index: 0,
                episode_seed: 0,
                base: base.view(),
                instruction: Some(bas_gate::Instruction::Text("pick up the milk")),
                probe_action: None,
                visual: None,
            });
            if let Err(e) = r {
                assert!(!e.to_string().is_empty());
            }
        }
        Err(e) => assert!(!e.to_string().is_empty()),
    }
}

/// `proxy_msgpack`: a client's observation and the upstream's response (`two_parts`). A prompt
/// is found or refused with a message; a response is calibrated into `actions` of the shape it
/// came with, or refused with a message.
pub fn proxy_msgpack(data: &[u8]) {
    static CAL: OnceLock<Calibrator> = OnceLock::new();
    let Some((obs, resp)) = two_parts(data) else { return };
    let prompt = match observation_prompt(obs) {
        Ok(p) => p,
        Err(e) => return assert!(e.starts_with("bas proxy: "), "{e}"),
    };
    assert!(!prompt.trim().is_empty());
    match calibrated_response(resp, &prompt, CAL.get_or_init(calibrator), Mode::Core, 0) {
        Ok(v) => {
            let sent = mnp::unpack(resp).expect("it decoded once");
            let shape = |v: &rmpv::Value| {
                mnp::get(v, "actions").and_then(|a| mnp::as_ndarray(a).ok()).map(|a| a.shape)
            };
            assert_eq!(shape(&v), shape(&sent), "the calibrated actions' shape");
            let _ = mnp::pack(&v);
        }
        Err(e) => assert!(e.starts_with("bas proxy: "), "{e}"),
    }
}

/// The seeds of every target's corpus, as `target/name` and bytes: one well-formed input per
/// path the target can take, so the fuzzer starts from inputs that get past the first checks.
pub fn seeds() -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut add = |name: &str, bytes: Vec<u8>| out.push((name.to_string(), bytes));

    let (h, p) = good_calibrate();
    add("request/calibrate-text", request_bytes(&h, &p));
    let mut features = RequestHeader { sections: instruction_free(), ..h };
    let mut payload = p[..280].to_vec();
    wire::put_f32s(&mut payload, &[0.1; 25]);
    features.sections[section::FEATURES] = 100;
    add("request/calibrate-features", request_bytes(&features, &payload));
    let mut probe = RequestHeader { kind: kind::PROBE, rows: 4, cols: 4, ..Default::default() };
    probe.mask_kind = wire::mask_kind::BINARY;
    probe.sections[section::IMAGE] = 48;
    probe.sections[section::MASK] = 16;
    let image: Vec<u8> = (0..48u8).chain((0..16).map(|i| i % 2)).collect();
    add("request/probe", request_bytes(&probe, &image));
    add(
        "request/info",
        request_bytes(&RequestHeader { kind: kind::INFO, ..Default::default() }, &[]),
    );

    let size = |w: u32, h: u32, selector: u8, rest: &[u8]| {
        [&w.to_le_bytes()[..], &h.to_le_bytes(), &[selector], rest].concat()
    };
    let rgb: Vec<u8> = (0..48).map(|i| (i * 5) as u8).collect();
    add("probe_size/none", size(4, 4, 0, &rgb));
    add("probe_size/binary", size(4, 4, 1, &[&rgb[..], &[1u8; 16]].concat()));
    let ids: Vec<u8> = (0..16u32).flat_map(|i| (i % 3).to_le_bytes()).collect();
    add("probe_size/ids-reference", size(4, 4, 0x82, &[&rgb[..], &ids].concat()));

    for id in [
        0x2A1u16, 0x2A2, 0x2A5, 0x2A8, 0x251, 0x261, 0x150, 0x151, 0x155, 0x159, 0x15A, 0x471,
        0x473, 0x4AF,
    ] {
        let frame = [
            &[2u8][..],
            &id.to_le_bytes(),
            &[8],
            &[1, 2, 3, 4, 5, 6, 7, 8],
            b"2A5#0102030405060708",
        ]
        .concat();
        add(&format!("can_frame/{id:03x}"), frame);
    }

    let rec = |id: &str, split: &str| {
        serde_json::json!({
            "record_id": id, "case_id": "c", "family": "target_object", "split": split, "source_state_id": id,
            "clean_instruction": "pick up the milk", "control_instruction": "grab the milk", "break_instruction": "pick up the ketchup",
            "clean_base_action": [0.1, 0.2, 0.3], "control_base_action": [0.1, 0.2, 0.3], "break_base_action": [0.1, 0.2, 0.3], "expert_action": [0.2, 0.2, 0.2]
        })
    };
    add(
        "records/two",
        serde_json::to_vec(&serde_json::json!([rec("a", "train"), rec("b", "val")])).expect("JSON"),
    );

    add("checkpoint/default", two_parts_bytes(CHECKPOINT_JSON, CHECKPOINT_WEIGHTS));

    let map = |entries: Vec<(&str, rmpv::Value)>| {
        rmpv::Value::Map(entries.into_iter().map(|(k, v)| (rmpv::Value::from(k), v)).collect())
    };
    let obs = mnp::pack(&map(vec![
        ("prompt", rmpv::Value::from("pick up the milk and place it in the basket")),
        ("observation/state", mnp::ndarray_f32(&[0.0; 8], &[8])),
    ]));
    let base: Vec<f32> = (0..70).map(|i| (i as f32 * 0.1).sin()).collect();
    for (name, actions) in
        [("f32", mnp::ndarray_f32(&base, &[10, 7])), ("f64", mnp::ndarray_f64(&base, &[10, 7]))]
    {
        let resp = mnp::pack(&map(vec![
            ("actions", actions),
            ("policy_timing", map(vec![("infer_ms", rmpv::Value::F64(1.0))])),
        ]));
        add(&format!("proxy_msgpack/{name}"), two_parts_bytes(&obs, &resp));
    }
    out.extend(conversation::seeds());
    out
}

/// A calibrate header's instruction section emptied (the features seed sends z(x) instead).
fn instruction_free() -> [u32; section::COUNT] {
    let (h, _) = good_calibrate();
    let mut s = h.sections;
    s[section::INSTRUCTION] = 0;
    s
}
