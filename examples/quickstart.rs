//! bas as a library in a few lines: train a core on synthetic stale-carrier records, then
//! calibrate one pi0.5-shaped chunk in core mode and one in pres mode with a probe view.
//! Run: cargo run --release --example quickstart

use bas_core::checkpoint::{ActionSpace, Checkpoint, Provenance};
use bas_core::records::RecordSet;
use bas_core::synth::{SynthConfig, generate};
use bas_core::train::{EncoderChoice, TrainConfig, fit_encoder, train};
use bas_core::{ActionChunk, objective::Preset};
use bas_gate::{
    Calibrator, GateConfig, Instruction, Mode, Probe, ProbeMask, Request, VisualFeatures,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // 1. Records and a trained core (in memory; `bas train` writes the same checkpoint to disk).
    let recs = generate(&SynthConfig { states: 200, horizon: 10, ..Default::default() });
    let set = RecordSet::from_json_bytes(serde_json::to_string(&recs)?.as_bytes())?;
    let encoder = fit_encoder(&set, &EncoderChoice::Bow)?;
    let cfg =
        TrainConfig { action_dim: Some(7), ..TrainConfig::preset(Preset::PaperThreeComponent) };
    let out = train(&set, encoder.clone(), &cfg, &mut |_| {})?;
    let provenance = Provenance {
        source: "examples/quickstart".into(),
        records_sha256: Some(set.sha256.clone()),
        record_count: Some(recs.len()),
        seed: Some(cfg.seed),
        carrier: None,
        bas_version: env!("CARGO_PKG_VERSION").into(),
    };
    let ckpt =
        Checkpoint::new(out.calibrator, encoder.spec(), &ActionSpace::default(), provenance)?;
    let calibrator = Calibrator::new(ckpt, None, GateConfig::default())?;

    // 2. The carrier's chunk for a changed instruction: core mode moves it.
    let r = &recs[0];
    let base = ActionChunk::new(10, 7, r.break_base_action.iter().map(|&v| v as f32).collect())?;
    let core = calibrator.calibrate(&Request::core(&base, &r.break_instruction))?;
    println!(
        "core: residual norm {:.4}, {:.1} us",
        core.trace.residual_norm,
        core.trace.timing_ms.end_to_end * 1e3
    );

    // 3. Preserving mode: the probe view of the camera image, the carrier's action and features
    //    on it (here made up), and the gate decides how much to blend in.
    let (w, h) = (224, 224);
    let image: Vec<u8> = (0..w * h * 3).map(|i| (i % 251) as u8).collect();
    let mask: Vec<u8> = (0..w * h).map(|i| u8::from(i % w > 100)).collect();
    let probe_view = Probe::default().apply(&image, w, h, ProbeMask::Binary(&mask))?;
    assert_eq!(probe_view.len(), image.len());
    let probe_action = ActionChunk::new(10, 7, base.as_slice().iter().map(|v| v + 0.05).collect())?;
    let (mid, probe_mid, late) = (vec![0.0f32; 64], vec![0.01f32; 64], vec![0.5f32; 64]);
    let pres = calibrator.calibrate(&Request {
        mode: Mode::Pres,
        step: 0,
        chunk_index: 0,
        episode_seed: 0,
        base: base.view(),
        instruction: Some(Instruction::Text(&r.clean_instruction)),
        probe_action: Some(probe_action.view()),
        visual: Some(VisualFeatures {
            mid: &mid,
            late: &late,
            probe_mid: &probe_mid,
            probe_late: &late,
        }),
    })?;
    println!("pres: {}", serde_json::to_string(&pres.trace)?);
    Ok(())
}
