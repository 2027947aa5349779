//! The reference's PyTorch checkpoints import without Python and calibrate to the reference's
//! own outputs (fixtures made with the reference implementation, see tests/data/reference).

use bas_core::checkpoint::{Checkpoint, reference_paths};
use bas_core::features::tokenize;
use bas_core::records::RecordSet;
use std::path::PathBuf;

fn data(dir: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/reference").join(dir)
}

fn check_fixture(dir: &str, layout: &str) {
    let (pt, md, vocab) = reference_paths(&data(dir));
    let ckpt = Checkpoint::import_reference(&pt, &md, &vocab).unwrap();
    assert_eq!(ckpt.meta.layout.as_str(), layout);
    let records = RecordSet::load(&data(dir).join("records.json")).unwrap();
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(data(dir).join("expected_calibrated.json")).unwrap(),
    )
    .unwrap();
    let expected = expected["records"].as_array().unwrap();
    assert_eq!(expected.len(), records.records.len());
    let enc = ckpt.encoder(None).unwrap();
    let mut max_diff = 0f32;
    for (rec, exp) in records.records.iter().zip(expected) {
        assert_eq!(exp["record_id"], rec.record_id.clone().unwrap());
        for (field, text, base) in [
            ("clean_calibrated_action", &rec.clean_instruction, &rec.clean_base_action),
            ("control_calibrated_action", &rec.control_instruction, &rec.control_base_action),
            ("break_calibrated_action", &rec.break_instruction, &rec.break_base_action),
        ] {
            let z = enc.encode(text).unwrap();
            let base: Vec<f32> = base.iter().map(|&v| v as f32).collect();
            let got = ckpt.calibrator.calibrate_flat(&base, &z, 1.0).unwrap();
            let want: Vec<f32> =
                exp[field].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
            assert_eq!(got.len(), want.len());
            for (g, w) in got.iter().zip(&want) {
                max_diff = max_diff.max((g - w).abs());
            }
        }
    }
    assert!(max_diff <= 1e-6, "{dir}: max abs difference {max_diff} > 1e-6");
}

#[test]
fn step_checkpoint_matches_reference_outputs() {
    check_fixture("step", "per_step");
}

#[test]
fn chunk_checkpoint_matches_reference_outputs() {
    check_fixture("chunk", "flattened_chunk");
}

#[test]
fn imported_checkpoint_round_trips_through_safetensors() {
    let (pt, md, vocab) = reference_paths(&data("step"));
    let ckpt = Checkpoint::import_reference(&pt, &md, &vocab).unwrap();
    let dir = tempdir("roundtrip");
    ckpt.save(&dir).unwrap();
    let back = Checkpoint::load(&dir).unwrap();
    assert_eq!(back.calibrator, ckpt.calibrator);
    assert_eq!(back.meta, ckpt.meta);
    assert_eq!(
        back.meta.provenance.records_sha256.as_deref(),
        Some("d4b4fa094a93b19f3288448e6f5e8409e22a674c7306865f8927f6e57dd1be90")
    );
}

#[test]
fn bow_vocabulary_matches_reference_first_seen_order() {
    // Rebuild the vocabulary from the train split exactly as the reference does and compare with
    // the vocab.json it wrote.
    for dir in ["step", "chunk"] {
        let records = RecordSet::load(&data(dir).join("records.json")).unwrap();
        let enc =
            bas_core::train::fit_encoder(&records, &bas_core::train::EncoderChoice::Bow).unwrap();
        let vocab: std::collections::HashMap<String, usize> =
            serde_json::from_str(&std::fs::read_to_string(data(dir).join("vocab.json")).unwrap())
                .unwrap();
        let bas_core::EncoderSpec::Bow { vocabulary } = enc.spec() else { panic!("bow expected") };
        assert_eq!(vocabulary.len(), vocab.len());
        for (i, tok) in vocabulary.iter().enumerate() {
            assert_eq!(vocab[tok], i, "{dir}: token {tok}");
        }
        assert!(tokenize("Put the RED mug!").iter().all(|t| vocab.contains_key(t)));
    }
}

#[test]
fn records_sha256_matches_reference_provenance() {
    let records = RecordSet::load(&data("step").join("records.json")).unwrap();
    assert_eq!(records.sha256, "d4b4fa094a93b19f3288448e6f5e8409e22a674c7306865f8927f6e57dd1be90");
}

#[test]
fn broken_artifacts_give_clear_errors() {
    let dir = tempdir("broken");
    let (pt, md, vocab) = reference_paths(&data("step"));
    // Vocabulary that disagrees with vocab_size.
    let small = dir.join("vocab.json");
    std::fs::write(&small, r#"{"put": 0}"#).unwrap();
    let e = Checkpoint::import_reference(&pt, &md, &small).unwrap_err().to_string();
    assert!(e.contains("vocab_size 13") && e.contains("vocab.json has 1"), "{e}");
    // Not a PyTorch file.
    let junk = dir.join("junk.pt");
    std::fs::write(&junk, b"not a zip").unwrap();
    let e = Checkpoint::import_reference(&junk, &md, &vocab).unwrap_err().to_string();
    assert!(e.contains("junk.pt") && e.contains("state_dict"), "{e}");
    // A .pt of the other layout: shapes disagree with the metadata.
    let (chunk_pt, _, _) = reference_paths(&data("chunk"));
    let e = Checkpoint::import_reference(&chunk_pt, &md, &vocab).unwrap_err().to_string();
    assert!(e.contains("net.0.weight") && e.contains("expected [64, 20]"), "{e}");
    // Missing checkpoint directory.
    let e = Checkpoint::load(&dir.join("nope")).unwrap_err().to_string();
    assert!(e.contains("calibrator.json"), "{e}");
}

fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("bas-core-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}
