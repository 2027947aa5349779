//! Property-based fuzzing of the files bas reads from outside the process: triplet records (the
//! reference JSON format) and checkpoints (`calibrator.json` + `calibrator.safetensors`). Any
//! bytes, and valid files with bytes flipped, load or are refused with a message; none panics.
//! `PROPTEST_CASES=20000 cargo test --release -p bas-core --test fuzz_files` runs longer.

use bas_core::checkpoint::Checkpoint;
use bas_core::records::RecordSet;
use proptest::prelude::*;
use std::path::{Path, PathBuf};

fn default_checkpoint() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/default-checkpoint")
}

fn records_json() -> Vec<u8> {
    let rec = |id: &str, split: &str, state: &str| {
        serde_json::json!({
            "record_id": id, "case_id": "c", "family": "target_object", "split": split, "source_state_id": state,
            "clean_instruction": "pick up the milk", "control_instruction": "grab the milk", "break_instruction": "pick up the ketchup",
            "clean_base_action": [0.1, 0.2, 0.3], "control_base_action": [0.1, 0.2, 0.3], "break_base_action": [0.1, 0.2, 0.3], "expert_action": [0.2, 0.2, 0.2]
        })
    };
    serde_json::to_vec(&serde_json::json!([rec("a", "train", "s0"), rec("b", "val", "s1")]))
        .unwrap()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_are_refused_as_records(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        if let Err(e) = RecordSet::from_json_bytes(&bytes) {
            prop_assert!(!e.to_string().is_empty());
        }
    }

    #[test]
    fn records_with_a_flipped_byte_load_or_are_refused(at in 0usize..2048, byte in any::<u8>()) {
        let mut b = records_json();
        let i = at % b.len();
        b[i] = byte;
        if let Err(e) = RecordSet::from_json_bytes(&b) {
            prop_assert!(!e.to_string().is_empty());
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    #[test]
    fn checkpoints_with_a_flipped_byte_load_or_are_refused(file in 0usize..2, at in any::<usize>(), byte in any::<u8>()) {
        let dir = std::env::temp_dir().join(format!("bas-fuzz-ckpt-{}-{}", std::process::id(), at % 100_000));
        std::fs::create_dir_all(&dir).unwrap();
        for f in ["calibrator.json", "calibrator.safetensors"] {
            std::fs::copy(default_checkpoint().join(f), dir.join(f)).unwrap();
        }
        let target = dir.join(["calibrator.json", "calibrator.safetensors"][file]);
        let mut b = std::fs::read(&target).unwrap();
        let i = at % b.len();
        b[i] = byte;
        std::fs::write(&target, &b).unwrap();
        let r = Checkpoint::load(&dir);
        let _ = std::fs::remove_dir_all(&dir);
        if let Err(e) = r {
            prop_assert!(!e.to_string().is_empty());
        }
    }
}
