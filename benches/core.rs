//! Benches of the calibration path: core forward (pi0.5 10x7, OFT 8x7, pi0 50x7) with
//! bow, hash and cached MiniLM features; the whole Calibrator in core mode; gate + fusion; the
//! probe on 224 and 256 images with and without a mask; one training epoch on 10,000 records.

use bas_core::checkpoint::{ActionSpace, Checkpoint, Provenance};
use bas_core::features::{BowEncoder, CachedEncoder, EncoderSpec, HashEncoder, InstructionEncoder};
use bas_core::mlp::{Mlp, MlpShape};
use bas_core::records::RecordSet;
use bas_core::synth::{SynthConfig, generate};
use bas_core::train::{EncoderChoice, TrainConfig, fit_encoder, train};
use bas_core::{ActionChunk, Layout, ResidualCalibrator};
use bas_gate::gate::{Gaps, factors, fuse_into};
use bas_gate::{
    BackgroundAttenuation, Calibrator, GateConfig, Instruction, Mode, Probe, ProbeMask, Request,
    VisualFeatures,
};
use std::hint::black_box;
use std::sync::Arc;

mod support;
use support::Bench;

const INSTRUCTION: &str = "pick up the alphabet soup and place it in the basket";

fn calibrator(feature_dim: usize) -> ResidualCalibrator {
    let shape = MlpShape { input: 7 + feature_dim, hidden: 64, output: 7 };
    let params = (0..shape.num_params()).map(|i| ((i as f32) * 0.618).sin() * 0.1).collect();
    ResidualCalibrator::from_mlp(
        Layout::PerStep,
        7,
        feature_dim,
        0.35,
        Mlp::from_params(shape, params).unwrap(),
    )
    .unwrap()
}

fn encoders() -> Vec<(&'static str, Arc<dyn InstructionEncoder>)> {
    let bow = BowEncoder::fit(
        bas_core::synth::OBJECTS
            .iter()
            .map(|o| format!("pick up the {o} and place it in the basket"))
            .collect::<Vec<_>>()
            .iter()
            .map(String::as_str),
    )
    .unwrap();
    let mut v: Vec<(&'static str, Arc<dyn InstructionEncoder>)> =
        vec![("bow", Arc::new(bow)), ("hash", Arc::new(HashEncoder::new(256).unwrap()))];
    match bas_core::features::minilm_encoder(None) {
        Ok(m) => v.push(("minilm", m)),
        Err(e) => eprintln!("minilm rows left out: {e}"),
    }
    v
}

fn core_forward(b: &mut Bench) {
    for (name, enc) in encoders() {
        let cached = CachedEncoder::new(enc.clone());
        cached.features(INSTRUCTION).unwrap();
        let cal = calibrator(enc.dim());
        for (h, label) in [(10, "10x7"), (8, "8x7"), (50, "50x7")] {
            let base =
                ActionChunk::new(h, 7, (0..h * 7).map(|i| (i as f32 * 0.1).sin() * 0.5).collect())
                    .unwrap();
            // Feature lookup (cache hit) + r_theta forward into the caller's slots.
            let mut out = vec![0f32; h * 7];
            b.run(&format!("core_forward/{name}/{label}"), || {
                let z = cached.features(black_box(INSTRUCTION)).unwrap();
                cal.calibrate_into(black_box(base.as_slice()), &z, 1.0, &mut out).unwrap()
            });
            // The same through the API that returns a new chunk (one allocation).
            b.run(&format!("core_forward/{name}/{label}/new-chunk"), || {
                let z = cached.features(black_box(INSTRUCTION)).unwrap();
                cal.calibrate(black_box(&base), &z, 1.0).unwrap()
            });
        }
    }
}

fn calibrator_core_mode(b: &mut Bench) {
    let enc = encoders().remove(0).1;
    let spec: EncoderSpec = enc.spec();
    let prov = Provenance::of("bench");
    let ckpt = Checkpoint::new(calibrator(enc.dim()), spec, &ActionSpace::default(), prov).unwrap();
    let cal = Calibrator::new(ckpt, None, GateConfig::default()).unwrap();
    let base = ActionChunk::new(10, 7, vec![0.1; 70]).unwrap();
    let probe = ActionChunk::new(10, 7, vec![0.2; 70]).unwrap();
    let (mid, pmid) = (vec![0.1f32; 1024], vec![0.12f32; 1024]);
    let (late, plate) = (vec![0.3f32; 1024], vec![0.3f32; 1024]);
    let vis = VisualFeatures { mid: &mid, late: &late, probe_mid: &pmid, probe_late: &plate };
    for mode in [Mode::Frozen, Mode::Core, Mode::Pres, Mode::Full] {
        let req = Request {
            mode,
            step: 0,
            chunk_index: 0,
            episode_seed: 0,
            base: base.view(),
            instruction: Some(Instruction::Text(INSTRUCTION)),
            probe_action: Some(probe.view()),
            visual: Some(vis),
        };
        b.run(&format!("calibrator_10x7_bow/{}", mode.as_str()), || {
            cal.calibrate(black_box(&req)).unwrap()
        });
    }
    let cfg = GateConfig::default();
    let mut out = base.as_slice().to_vec();
    b.run("gate_fusion_10x7_1024d", || {
        let gaps = Gaps {
            visual: bas_gate::gate::feature_gap("mid", &mid, &pmid, false).unwrap(),
            semantic: bas_gate::gate::feature_gap("late", &late, &plate, false).unwrap(),
            action: bas_gate::gate::action_gap(base.as_slice(), probe.as_slice(), 7),
        };
        let tau = factors(&cfg, 0, 0, &gaps).gate();
        out.copy_from_slice(base.as_slice());
        fuse_into(&mut out, probe.as_slice(), cfg.alpha, tau);
        out[0]
    });
}

fn probe(b: &mut Bench) {
    for size in [224usize, 256] {
        let n = size * size;
        let img: Vec<u8> = (0..3 * n).map(|i| ((i * 2654435761) >> 7) as u8).collect();
        let mask: Vec<u8> =
            (0..n).map(|i| u8::from((i % size) > size / 3 && (i / size) > size / 2)).collect();
        let mut out = vec![0u8; 3 * n];
        for (att_name, att) in [
            ("canonical", BackgroundAttenuation::default()),
            ("reference", BackgroundAttenuation::reference()),
        ] {
            let p = Probe::new(att);
            b.run(&format!("probe/{att_name}/mask-free/{size}"), || {
                p.apply_into(black_box(&img), size, size, ProbeMask::None, &mut out).unwrap()
            });
            b.run(&format!("probe/{att_name}/mask/{size}"), || {
                p.apply_into(black_box(&img), size, size, ProbeMask::Binary(&mask), &mut out)
                    .unwrap()
            });
        }
    }
}

fn training_epoch(b: &mut Bench) {
    if !b.wants("training/one_epoch_10000_records_1x7_bow") {
        return;
    }
    let recs = generate(&SynthConfig { states: 10_000, ..Default::default() });
    let set = RecordSet::from_json_bytes(serde_json::to_string(&recs).unwrap().as_bytes()).unwrap();
    let enc = fit_encoder(&set, &EncoderChoice::Bow).unwrap();
    let cfg = TrainConfig {
        epochs: 1,
        ..TrainConfig::preset(bas_core::objective::Preset::PaperThreeComponent)
    };
    b.run("training/one_epoch_10000_records_1x7_bow", || {
        train(&set, enc.clone(), &cfg, &mut |_| {}).unwrap()
    });
}

fn main() {
    let mut b = Bench::from_args();
    core_forward(&mut b);
    calibrator_core_mode(&mut b);
    probe(&mut b);
    training_epoch(&mut b);
}
