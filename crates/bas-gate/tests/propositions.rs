//! Property tests of the method's guarantees. The paper's text is not in this repository; these
//! are its Propositions 1-5 as this project states them (docs/method.md, "The method's guarantees"):
//!  P1 identity: a zero residual (fresh calibrator) or lambda = 0 gives a_br = a0.
//!  P2 bounded correction: |a_br - a0|_inf <= lambda * delta_scale, for any weights.
//!  P3 gate closure: tau = 0 (phase over, no visual or action evidence, or a large semantic gap)
//!     or alpha = 0 gives a_pres = a0 and a_full = a_br.
//!  P4 weak fusion: a_pres lies on the segment [a0, a_sty], ||a_pres - a0|| = alpha tau ||a_sty - a0||
//!     <= alpha ||a_sty - a0||.
//!  P5 gate monotonicity: tau in [0, 1], non-increasing in the step and the semantic gap,
//!     non-decreasing in the visual and action gaps.
//! And the probe: pixels inside the mask are bit-exact, the size is kept.

use bas_core::checkpoint::{ActionSpace, Checkpoint, Provenance};
use bas_core::features::EncoderSpec;
use bas_core::mlp::{Mlp, MlpShape};
use bas_core::{ActionChunk, Layout, ResidualCalibrator};
use bas_gate::gate::{Gaps, factors};
use bas_gate::{
    Calibrator, GateConfig, Instruction, Mode, Probe, ProbeMask, Request, VisualFeatures,
};
use proptest::prelude::*;

const D: usize = 7;
const VOCAB: [&str; 6] = ["pick", "up", "the", "milk", "ketchup", "basket"];

fn checkpoint(params: Vec<f32>, hidden: usize) -> Checkpoint {
    let shape = MlpShape { input: D + VOCAB.len(), hidden, output: D };
    let mlp = Mlp::from_params(shape, params).unwrap();
    let cal = ResidualCalibrator::from_mlp(Layout::PerStep, D, VOCAB.len(), 0.35, mlp).unwrap();
    let prov = Provenance {
        source: "proptest".into(),
        records_sha256: None,
        record_count: None,
        seed: None,
        carrier: None,
        bas_version: "test".into(),
    };
    Checkpoint::new(
        cal,
        EncoderSpec::Bow { vocabulary: VOCAB.iter().map(|s| s.to_string()).collect() },
        &ActionSpace::default(),
        prov,
    )
    .unwrap()
}

fn n_params(hidden: usize) -> usize {
    MlpShape { input: D + VOCAB.len(), hidden, output: D }.num_params()
}

fn chunk(h: usize) -> impl Strategy<Value = ActionChunk> {
    prop::collection::vec(-1.0f32..1.0, h * D).prop_map(move |v| ActionChunk::new(h, D, v).unwrap())
}

fn weights(hidden: usize) -> impl Strategy<Value = Vec<f32>> {
    prop::collection::vec(-2.0f32..2.0, n_params(hidden))
}

fn request<'a>(
    mode: Mode,
    step: u64,
    base: &'a ActionChunk,
    probe: &'a ActionChunk,
    vis: VisualFeatures<'a>,
) -> Request<'a> {
    Request {
        mode,
        step,
        chunk_index: step / 8,
        episode_seed: 0,
        base: base.view(),
        instruction: Some(Instruction::Text("pick up the ketchup")),
        probe_action: Some(probe.view()),
        visual: Some(vis),
    }
}

fn l2(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>().sqrt()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn p1_zero_residual_is_identity(base in chunk(4), lambda in 0.0f32..3.0, w in weights(8)) {
        // Zero last layer = the fresh calibrator.
        let mut zeroed = w.clone();
        let last = n_params(8) - (8 * D + D);
        zeroed[last..].iter_mut().for_each(|v| *v = 0.0);
        let cal = Calibrator::new(checkpoint(zeroed, 8), None, GateConfig::default()).unwrap().with_residual_scale(lambda).unwrap();
        prop_assert_eq!(cal.calibrate(&Request::core(&base, "pick up the milk")).unwrap().action, base.clone());
        let cal = Calibrator::new(checkpoint(w, 8), None, GateConfig::default()).unwrap().with_residual_scale(0.0).unwrap();
        prop_assert_eq!(cal.calibrate(&Request::core(&base, "pick up the milk")).unwrap().action, base);
    }

    #[test]
    fn p2_correction_is_bounded(base in chunk(3), lambda in 0.0f32..2.0, w in weights(8)) {
        let cal = Calibrator::new(checkpoint(w, 8), None, GateConfig::default()).unwrap().with_residual_scale(lambda).unwrap();
        let out = cal.calibrate(&Request::core(&base, "pick up the ketchup")).unwrap();
        for (a, b) in out.action.as_slice().iter().zip(base.as_slice()) {
            prop_assert!((a - b).abs() <= lambda * 0.35 + 1e-6);
        }
    }

    #[test]
    fn p3_closed_gate_returns_the_anchor(base in chunk(2), probe in chunk(2), w in weights(8), late in 8u64..100, alpha in 0.0f32..1.0) {
        let cal = Calibrator::new(checkpoint(w, 8), None, GateConfig { alpha, ..GateConfig::default() }).unwrap();
        let f = [1.0f32, 0.0, 0.5];
        let g = [0.0f32, 1.0, 0.5];
        let vis = VisualFeatures { mid: &f, late: &f, probe_mid: &g, probe_late: &f };
        let core = cal.calibrate(&Request { mode: Mode::Core, ..request(Mode::Core, late, &base, &probe, vis) }).unwrap().action;
        // Phase over (step >= horizon 8): tau = 0.
        let pres = cal.calibrate(&request(Mode::Pres, late, &base, &probe, vis)).unwrap();
        prop_assert_eq!(pres.trace.tau, 0.0);
        prop_assert_eq!(&pres.action, &base);
        let full = cal.calibrate(&request(Mode::Full, late, &base, &probe, vis)).unwrap();
        prop_assert_eq!(&full.action, &core);
        // No visual evidence (identical mid features): tau = 0 at any step.
        let same = VisualFeatures { mid: &f, late: &f, probe_mid: &f, probe_late: &f };
        prop_assert_eq!(cal.calibrate(&request(Mode::Pres, 0, &base, &probe, same)).unwrap().action, base.clone());
        // alpha = 0.
        let off = Calibrator::preserving_only(GateConfig { alpha: 0.0, ..GateConfig::default() }).unwrap();
        prop_assert_eq!(off.calibrate(&request(Mode::Pres, 0, &base, &probe, vis)).unwrap().action, base);
    }

    #[test]
    fn p4_fusion_stays_on_the_segment(base in chunk(2), probe in chunk(2), gv in 0.0f32..1.0, alpha in 0.0f32..1.0) {
        let cal = Calibrator::preserving_only(GateConfig { alpha, ..GateConfig::default() }).unwrap();
        let f = [0.0f32, 0.0];
        let g = [gv, 0.0];
        let vis = VisualFeatures { mid: &f, late: &f, probe_mid: &g, probe_late: &f };
        let out = cal.calibrate(&request(Mode::Pres, 0, &base, &probe, vis)).unwrap();
        let (a0, a, s) = (base.as_slice(), out.action.as_slice(), probe.as_slice());
        for k in 0..a.len() {
            prop_assert!(a[k] >= a0[k].min(s[k]) - 1e-6 && a[k] <= a0[k].max(s[k]) + 1e-6);
        }
        let w = out.trace.fusion_weight;
        prop_assert!((l2(a, a0) - w * l2(s, a0)).abs() <= 1e-4);
        prop_assert!(l2(a, a0) <= alpha * l2(s, a0) + 1e-4);
    }

    #[test]
    fn p5_gate_is_monotone(step in 0u64..20, vis in 0.0f32..1.0, sem in 0.0f32..1.0, act in 0.0f32..0.5, dv in 0.0f32..0.5, ds in 0.0f32..0.5) {
        let cfg = GateConfig::default();
        let tau = |s: u64, g: Gaps| factors(&cfg, s, s / 8, &g).gate();
        let g = Gaps { visual: vis, semantic: sem, action: act };
        let t = tau(step, g);
        prop_assert!((0.0..=1.0).contains(&t));
        prop_assert!(tau(step + 1, g) <= t);
        let more_sem = Gaps { semantic: sem + ds, ..g };
        let more_vis = Gaps { visual: vis + dv, ..g };
        let more_act = Gaps { action: act + dv, ..g };
        prop_assert!(tau(step, more_sem) <= t);
        prop_assert!(tau(step, more_vis) >= t);
        prop_assert!(tau(step, more_act) >= t);
    }

    #[test]
    fn probe_keeps_masked_pixels_bit_exact(w in 1usize..24, h in 1usize..24, seed in any::<u64>(), reference in any::<bool>()) {
        let n = w * h;
        let img: Vec<u8> = (0..3 * n).map(|i| (seed.wrapping_mul(i as u64 + 1) >> 13) as u8).collect();
        let mask: Vec<u8> = (0..n).map(|i| ((seed >> (i % 64)) & 1) as u8).collect();
        let att = if reference { bas_gate::BackgroundAttenuation::reference() } else { bas_gate::BackgroundAttenuation::default() };
        let out = Probe::new(att).apply(&img, w, h, ProbeMask::Binary(&mask)).unwrap();
        prop_assert_eq!(out.len(), img.len());
        for i in (0..n).filter(|&i| mask[i] != 0) {
            prop_assert_eq!(&out[3 * i..3 * i + 3], &img[3 * i..3 * i + 3]);
        }
    }
}

#[test]
fn reference_attenuation_matches_pillow_output() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/reference_attenuation.json"
    ))
    .unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let bytes = |k: &str| {
        v[k].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as u8).collect::<Vec<u8>>()
    };
    let (w, h) = (v["width"].as_u64().unwrap() as usize, v["height"].as_u64().unwrap() as usize);
    let out = Probe::new(bas_gate::BackgroundAttenuation::reference())
        .apply(&bytes("input"), w, h, ProbeMask::None)
        .unwrap();
    assert_eq!(out, bytes("expected"));
}

#[test]
fn modes_need_their_inputs_and_name_what_is_missing() {
    let ckpt = checkpoint(vec![0.1; n_params(4)], 4);
    let cal = Calibrator::new(ckpt, None, GateConfig::default()).unwrap();
    let base = ActionChunk::new(2, D, vec![0.0; 2 * D]).unwrap();
    let bad = ActionChunk::new(3, D, vec![0.0; 3 * D]).unwrap();
    let mut req = Request::core(&base, "pick up the milk");
    req.mode = Mode::Pres;
    let e = cal.calibrate(&req).err().unwrap().to_string();
    assert!(e.contains("mode pres needs probe_action"), "{e}");
    req.probe_action = Some(bad.view());
    let f = [0.0f32; 3];
    req.visual = Some(VisualFeatures { mid: &f, late: &f, probe_mid: &f, probe_late: &f });
    let e = cal.calibrate(&req).err().unwrap().to_string();
    assert!(e.contains("probe_action") && e.contains("2 x 7"), "{e}");
    let short = [0.0f32; 2];
    req.probe_action = Some(base.view());
    req.visual = Some(VisualFeatures { mid: &f, late: &f, probe_mid: &short, probe_late: &f });
    assert!(cal.calibrate(&req).err().unwrap().to_string().contains("mid-level visual features"));
    let z = [0.0f32; 5];
    let e = cal
        .calibrate(&Request {
            instruction: Some(Instruction::Features(&z)),
            ..Request::core(&base, "")
        })
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("expected 6 dims, got 5 dims") && e.contains("bow"), "{e}");
    let z = [0.0, f32::NAN, 0.0, 0.0, 0.0, 0.0];
    assert!(
        cal.calibrate(&Request {
            instruction: Some(Instruction::Features(&z)),
            ..Request::core(&base, "")
        })
        .is_err()
    );
    let pres_only = Calibrator::preserving_only(GateConfig::default()).unwrap();
    let e = pres_only.calibrate(&Request::core(&base, "x")).err().unwrap().to_string();
    assert!(e.contains("mode core needs a trained checkpoint"), "{e}");
    assert!(
        "fast"
            .parse::<Mode>()
            .unwrap_err()
            .to_string()
            .contains("frozen, core, random, random_per_row, pres, full")
    );
}

#[test]
fn an_instruction_of_only_whitespace_is_no_instruction() {
    let cal = Calibrator::new(checkpoint(vec![0.1; n_params(4)], 4), None, GateConfig::default())
        .unwrap();
    let base = ActionChunk::new(2, D, vec![0.0; 2 * D]).unwrap();
    for text in ["", "   ", "\t\n "] {
        for mode in [Mode::Core, Mode::Random, Mode::RandomPerRow] {
            let req = Request { mode, ..Request::core(&base, text) };
            let e = cal.calibrate(&req).err().map(|e| e.to_string()).unwrap_or_default();
            assert!(
                e.contains("needs an instruction") && e.contains("only whitespace"),
                "{text:?} {mode}: {e}"
            );
        }
    }
    let frozen = Request { mode: Mode::Frozen, ..Request::core(&base, " ") };
    assert_eq!(cal.calibrate(&frozen).unwrap().action.as_slice(), base.as_slice());
    assert!(cal.calibrate(&Request::core(&base, " pick up the milk ")).is_ok());
}

#[test]
fn random_modes_match_core_norm_with_another_direction() {
    let params: Vec<f32> = (0..n_params(8)).map(|i| ((i as f32) * 0.618).sin()).collect();
    let cal = Calibrator::new(checkpoint(params, 8), None, GateConfig::default()).unwrap();
    let base =
        ActionChunk::new(3, D, (0..3 * D).map(|i| (i as f32 * 0.1).sin() * 0.5).collect()).unwrap();
    let core = cal.calibrate(&Request::core(&base, "pick up the ketchup")).unwrap();
    let with = |mode: Mode, seed: u64, chunk_index: u64| {
        let req = Request {
            mode,
            episode_seed: seed,
            chunk_index,
            ..Request::core(&base, "pick up the ketchup")
        };
        cal.calibrate(&req).unwrap()
    };
    for mode in [Mode::Random, Mode::RandomPerRow] {
        let random = with(mode, 0, 0);
        assert_ne!(random.action, core.action, "{mode}");
        for t in 0..3 {
            let n = |a: &ActionChunk| l2(&a.row(t)[..6], &base.row(t)[..6]);
            assert!(
                (n(&core.action) - n(&random.action)).abs() < 1e-4
                    || random.action.row(t)[..6].iter().any(|v| v.abs() == 1.0),
                "{mode} row {t}: the core's norm"
            );
            // random keeps the core's gripper residual, random_per_row the carrier's gripper.
            let gripper = if mode == Mode::Random { &core.action } else { &base };
            assert_eq!(random.action.row(t)[6], gripper.row(t)[6], "{mode} row {t}");
        }
        // Each episode draws its own directions: another episode seed, another action; the
        // same seed, the same action (and the trace records the seed).
        let (a, b) = (with(mode, 1_000_007, 0), with(mode, 1_000_008, 0));
        assert_ne!(a.action, b.action, "{mode}");
        assert_eq!(with(mode, 1_000_007, 0).action, a.action, "{mode}");
        assert_eq!(a.trace.episode_seed, 1_000_007);
        // random turns every chunk of an episode by the same rotation; random_per_row redraws.
        let later = with(mode, 1_000_007, 5);
        assert_eq!(later.action == a.action, mode == Mode::Random, "{mode}");
    }
    assert!(core.trace.residual_norm > 0.0);
    let json = serde_json::to_value(&core.trace).unwrap();
    for key in ["calibration", "gate_fusion", "end_to_end"] {
        assert!(json["timing_ms"][key].is_number(), "{key}");
    }
}
