//! Serving a calibrate request allocates nothing: heap allocations on this thread are
//! counted by a global allocator around `Handler::handle` (the request read in place, the action
//! written into the response's slots) and the cadence wait's `Handler::warm`.

use bas_core::ActionChunk;
use bas_core::checkpoint::Checkpoint;
use bas_gate::{Calibrator, GateConfig, Instruction, Mode, Request, VisualFeatures};
use bas_service::handler::{Handler, ServerInfo};
use bas_service::wire::{self, RequestHeader, status};
use std::sync::Arc;

#[path = "../../bas-core/tests/support/counting.rs"]
mod counting;
use counting::allocations_in;

/// A request as a client's loan holds it (8-byte aligned words).
fn encode(req: &Request<'_>) -> (RequestHeader, Vec<u64>, usize) {
    let (h, len) = wire::calibrate_header(req).unwrap();
    let mut words = vec![0u64; len.div_ceil(8)];
    wire::write_calibrate(req, &mut bytemuck::cast_slice_mut(&mut words)[..len]);
    (h, words, len)
}

#[test]
fn a_served_chunk_allocates_nothing() {
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/default-checkpoint");
    let cal =
        Calibrator::new(Checkpoint::load(&dir).unwrap(), None, GateConfig::default()).unwrap();
    let z = vec![0.25f32; cal.core().unwrap().checkpoint.calibrator.feature_dim()];
    let info = ServerInfo {
        protocol_version: wire::PROTOCOL_VERSION,
        service: "allocations".into(),
        checkpoint: serde_json::json!({}),
        modes: vec!["core", "full"],
        gate: GateConfig::default(),
        max_clients: 1,
        max_request_bytes: 1 << 16,
        wait: "cadence".into(),
        bas_version: "test",
    };
    let mut handler = Handler::new(Arc::new(cal), info);
    handler.keep_for_warmup();

    let base =
        ActionChunk::new(10, 7, (0..70).map(|i| (i as f32 * 0.1).sin() * 0.5).collect()).unwrap();
    let probe =
        ActionChunk::new(10, 7, base.as_slice().iter().map(|v| v + 0.02).collect()).unwrap();
    let (mid, late) = (vec![0.5f32; 64], vec![0.25f32; 32]);
    let (pmid, plate) = (vec![0.45f32; 64], vec![0.3f32; 32]);
    let text = Request::core(&base, "pick up the milk and place it in the basket");
    let features = Request { instruction: Some(Instruction::Features(&z)), ..text };
    let full = Request {
        mode: Mode::Full,
        probe_action: Some(probe.view()),
        visual: Some(VisualFeatures {
            mid: &mid,
            late: &late,
            probe_mid: &pmid,
            probe_late: &plate,
        }),
        ..text
    };
    let mut out = Vec::new();
    for (what, req) in [("text", text), ("features", features), ("full", full)] {
        let (h, words, len) = encode(&req);
        let payload = &bytemuck::cast_slice::<u64, u8>(&words)[..len];
        let expected = Calibrator::calibrate(
            &Calibrator::new(Checkpoint::load(&dir).unwrap(), None, GateConfig::default()).unwrap(),
            &req,
        )
        .unwrap();
        // The first calls grow the scratch, the encoder cache and the output.
        for _ in 0..3 {
            assert_eq!(handler.handle(&h, payload, &mut out).status, status::OK, "{what}");
            handler.warm();
        }
        let n = allocations_in(|| {
            for _ in 0..100 {
                let r = handler.handle(&h, payload, &mut out);
                assert_eq!((r.status, r.rows, r.cols), (status::OK, 10, 7));
                handler.warm();
            }
        });
        assert_eq!(n, 0, "{what}: {n} heap allocations in 100 served chunks");
        let mut action = vec![0f32; 70];
        wire::read_f32s(&out, &mut action);
        assert_eq!(action, expected.action.as_slice(), "{what}: the answer is the calibrator's");
    }
    // Every f32 section was read in place; and the counter does see allocations.
    assert_eq!(handler.info_json()["sections_copied"], 0);
    assert!(allocations_in(|| drop(handler.info_json())) > 0);
}
