//! Property-based fuzzing of everything a request can reach (`cargo fuzz` needs a nightly
//! toolchain these machines do not have, so proptest generates the inputs): arbitrary headers and
//! payloads through `Handler::handle` (calibrate, probe, info and unknown kinds), the wire's
//! section splitting, and the proxy's msgpack-numpy decoding. The properties: nothing panics (the
//! handler's panic guard would turn one into status 6, which is asserted never to happen), every
//! refusal has a message, and a valid request after any number of bad ones is still answered.
//! `PROPTEST_CASES=100000 cargo test --release -p bas-service --test fuzz_handler` runs longer.

use bas_core::checkpoint::Checkpoint;
use bas_gate::{Calibrator, GateConfig};
use bas_service::handler::{Handler, ServerInfo};
use bas_service::wire::{self, RequestHeader, kind, mask_kind, section, status};
use proptest::prelude::*;
use std::sync::Arc;

fn handler() -> Handler {
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/default-checkpoint");
    let cal =
        Calibrator::new(Checkpoint::load(&dir).unwrap(), None, GateConfig::default()).unwrap();
    let info = ServerInfo {
        protocol_version: wire::PROTOCOL_VERSION,
        service: "fuzz".into(),
        checkpoint: serde_json::json!({}),
        modes: vec!["core"],
        gate: GateConfig::default(),
        max_clients: 1,
        max_request_bytes: 1 << 16,
        wait: "spin".into(),
        bas_version: "fuzz",
    };
    Handler::new(Arc::new(cal), info)
}

/// A well-formed core request for the default checkpoint (10 x 7, text instruction).
fn good() -> (RequestHeader, Vec<u8>) {
    let base: Vec<f32> = (0..70).map(|i| (i as f32 * 0.1).sin()).collect();
    let mut payload = Vec::new();
    wire::put_f32s(&mut payload, &base);
    let text = b"pick up the milk and place it in the basket";
    payload.extend_from_slice(text);
    let mut h =
        RequestHeader { kind: kind::CALIBRATE, mode: 1, rows: 10, cols: 7, ..Default::default() };
    h.sections[section::BASE] = 280;
    h.sections[section::INSTRUCTION] = text.len() as u32;
    (h, payload)
}

fn header() -> impl Strategy<Value = RequestHeader> {
    (
        prop_oneof![Just(wire::MAGIC), any::<u32>()],
        prop_oneof![Just(wire::PROTOCOL_VERSION), any::<u16>()],
        prop_oneof![Just(kind::CALIBRATE), Just(kind::PROBE), Just(kind::INFO), any::<u16>()],
        0u32..8,
        any::<u64>(),
        prop_oneof![0u32..64, any::<u32>()],
        prop_oneof![0u32..64, any::<u32>()],
        prop_oneof![
            Just(mask_kind::NONE),
            Just(mask_kind::BINARY),
            Just(mask_kind::IDS),
            any::<u32>()
        ],
        0u32..3,
        proptest::array::uniform8(prop_oneof![0u32..512, any::<u32>()]),
    )
        .prop_map(
            |(magic, version, k, mode, step, rows, cols, mask, attenuation, sections)| {
                let mut h = RequestHeader {
                    magic,
                    version,
                    kind: k,
                    mode,
                    step,
                    rows,
                    cols,
                    mask_kind: mask,
                    attenuation,
                    ..Default::default()
                };
                for (dst, src) in h.sections.iter_mut().zip(sections) {
                    *dst = src;
                }
                h
            },
        )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]

    #[test]
    fn any_request_gets_an_answer_and_never_a_panic(h in header(), payload in proptest::collection::vec(any::<u8>(), 0..2048)) {
        let mut hd = handler();
        let mut out = Vec::new();
        let r = hd.handle(&h, &payload, &mut out);
        prop_assert_ne!(r.status, status::INTERNAL, "a panic was caught: {}", String::from_utf8_lossy(&out));
        if r.status != status::OK {
            prop_assert!(!out.is_empty(), "a refusal without a message");
        }
        let (g, p) = good();
        prop_assert_eq!(hd.handle(&g, &p, &mut out).status, status::OK, "the next good request");
    }

    #[test]
    fn good_requests_with_one_mutated_byte_never_panic(at in 0usize..323, byte in any::<u8>(), field in 0usize..6, value in any::<u32>()) {
        let (mut h, mut p) = good();
        if at < p.len() {
            p[at] = byte;
        }
        match field {
            0 => h.rows = value,
            1 => h.cols = value,
            2 => h.sections[section::BASE] = value,
            3 => h.sections[section::INSTRUCTION] = value,
            4 => h.sections[section::FEATURES] = value % 1024,
            _ => h.mode = value % 8,
        }
        let mut out = Vec::new();
        let r = handler().handle(&h, &p, &mut out);
        prop_assert_ne!(r.status, status::INTERNAL, "{}", String::from_utf8_lossy(&out));
    }

    #[test]
    fn probe_sizes_never_allocate_what_the_payload_does_not_hold(rows in any::<u32>(), cols in any::<u32>(), len in 0usize..4096) {
        let mut h = RequestHeader { kind: kind::PROBE, rows, cols, ..Default::default() };
        h.sections[section::IMAGE] = len as u32;
        let mut out = Vec::new();
        let r = handler().handle(&h, &vec![7u8; len], &mut out);
        let fits = (rows as usize).checked_mul(cols as usize).and_then(|n| n.checked_mul(3)) == Some(len) && len > 0;
        prop_assert_eq!(r.status == status::OK, fits, "{}", String::from_utf8_lossy(&out));
        prop_assert!(out.len() <= len.max(256));
    }

    #[test]
    fn msgpack_numpy_decoding_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        if let Ok(v) = bas_service::msgpack_numpy::unpack(&bytes)
            && let Some(a) = bas_service::msgpack_numpy::get(&v, "actions") {
                let _ = bas_service::msgpack_numpy::as_ndarray(a).and_then(|nd| nd.to_f32());
            }
    }
}

/// The cadence wait's warm-up (`Handler::warm`) computes the last answered calibrate request again:
/// it counts nothing, and the next request is answered exactly as before.
#[test]
fn warming_recomputes_the_last_request_and_counts_nothing() {
    let mut hd = handler();
    hd.warm(); // not asked to keep requests: nothing to do
    hd.keep_for_warmup();
    hd.warm(); // no request yet
    let (g, p) = good();
    let mut out = Vec::new();
    assert_eq!(hd.handle(&g, &p, &mut out).status, status::OK);
    let (first, before) = (out.clone(), hd.info_json());
    for _ in 0..3 {
        hd.warm();
    }
    let after = hd.info_json();
    assert_eq!(after["requests_served"], before["requests_served"]);
    assert_eq!(after["latency"]["window"], before["latency"]["window"]);
    assert_eq!(hd.handle(&g, &p, &mut out).status, status::OK);
    assert_eq!(out, first);
    assert_eq!(hd.info_json()["requests_served"], 2);
}
