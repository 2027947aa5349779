import json

import numpy as np
import pytest

import bas_py
from conftest import CHECKPOINT, chunk

OBJECTS = ["milk", "ketchup", "butter", "orange juice"]


def records(n=80):
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        clean, other = OBJECTS[i % 2], OBJECTS[2 + i % 2]
        expert = rng.uniform(-1, 1, 7).astype(np.float32)
        stale = expert + rng.normal(0, 0.02, 7)  # the carrier ignores the words
        out.append(
            bas_py.triplet_record(
                case_id=f"{clean}_to_{other}",
                family="target_object",
                split=["train", "train", "train", "val", "test"][i % 5],
                record_id=f"r{i}",
                source_state_id=f"s{i}",
                clean_instruction=f"pick up the {clean} and place it in the basket",
                control_instruction=f"grab the {clean} and put it in the basket",
                break_instruction=f"pick up the {other} and place it in the basket",
                clean_base_action=stale,
                control_base_action=stale + rng.normal(0, 0.01, 7),
                break_base_action=stale + rng.normal(0, 0.01, 7),
                expert_action=expert,
                action_space="libero_env",
            )
        )
    return out


def test_train_from_numpy_records_then_load(tmp_path):
    recs = records()
    path = tmp_path / "records.json"
    bas_py.save_records(recs, path)
    assert json.loads(path.read_text())[0]["clean_instruction"].startswith("pick up the milk")
    summary = bas_py.train(path, tmp_path / "ckpt", epochs=30, seed=3)
    assert summary["val_metrics"]["break_gt_control_rate_clean_ref"] >= 0.9
    assert summary["test_metrics"]["num_records"] == 16
    for f in ["calibrator.json", "calibrator.safetensors", "history.csv", "history.json", "results.json"]:
        assert (tmp_path / "ckpt" / f).is_file()
    cal = bas_py.Calibrator.load(tmp_path / "ckpt")
    assert cal.metadata()["provenance"]["source"] == "bas_py.train"
    assert cal.calibrate(chunk(0)[0], "pick up the milk and place it in the basket").action.shape == (7,)
    # The same records as a list give the same checkpoint.
    again = bas_py.train(recs, tmp_path / "ckpt2", epochs=30, seed=3)
    assert again["best_val_loss_total"] == summary["best_val_loss_total"]


def test_training_errors_name_what_was_wrong(tmp_path):
    with pytest.raises(ValueError, match="unknown training option `epoch`"):
        bas_py.train(records(), tmp_path / "x", epoch=3)
    with pytest.raises(ValueError, match="unknown objective preset `paper`"):
        bas_py.train(records(), tmp_path / "x", preset="paper")
    bad = records()
    bad[4]["expert_action"] = bad[4]["expert_action"][:5]
    with pytest.raises(ValueError, match="record r4.*expert_action"):
        bas_py.train(bad, tmp_path / "x")
    with pytest.raises(ValueError, match="split must be train, val or test"):
        bas_py.triplet_record(case_id="c", family="f", split="holdout", clean_instruction="a", control_instruction="b", break_instruction="c",
                              clean_base_action=np.zeros(3), control_base_action=np.zeros(3), break_base_action=np.zeros(3), expert_action=np.zeros(3))
    with pytest.raises(ValueError, match="expert_action has 2 values, expected 3"):
        bas_py.triplet_record(case_id="c", family="f", split="train", clean_instruction="a", control_instruction="b", break_instruction="c",
                              clean_base_action=np.zeros(3), control_base_action=np.zeros(3), break_base_action=np.zeros(3), expert_action=np.zeros(2))


@pytest.mark.parametrize("option,value,expected", [
    ("epochs", -1, "whole number >= 1"), ("epochs", "5", "whole number >= 1"), ("epochs", 2.7, "whole number >= 1"), ("epochs", True, "whole number >= 1"),
    ("batch_size", -5, "whole number >= 1"), ("hidden_dim", -3, "whole number >= 1"), ("seed", -1, "whole number >= 0"),
    ("lambda_margin", "x", "finite number"), ("lr", None, None), ("encoder", 5, "expected a string"), ("quiet", "yes", "True or False"),
])
def test_options_of_the_wrong_type_or_range_are_refused_not_defaulted(tmp_path, option, value, expected):
    # These used to fall back to the defaults without a word.
    if expected is None:  # None means "not given": the default applies
        bas_py.train(records(), tmp_path / "ok", epochs=2, **{option: value})
        return
    with pytest.raises(ValueError, match=f"`{option}` is .*{expected}"):
        bas_py.train(records(), tmp_path / "x", **{option: value})


def test_unknown_gate_keys_are_refused_like_serve_config():
    with pytest.raises(ValueError, match="bogus"):
        bas_py.Calibrator.load(CHECKPOINT, gate={"bogus": 1})
    assert bas_py.Calibrator.load(CHECKPOINT, gate={"alpha": 0.5}) is not None


def test_a_wheel_without_minilm_refuses_it_by_name_and_keeps_bow_and_hash(tmp_path):
    """The default wheel is built without candle (bas-core's `minilm` feature is opt-in): a MiniLM
    checkpoint or training run is refused with the way to a build that has it."""
    import shutil

    ckpt = tmp_path / "minilm-ckpt"
    shutil.copytree(CHECKPOINT, ckpt)
    meta = json.loads((ckpt / "calibrator.json").read_text())
    meta["encoder"] = {"id": "minilm", "model": "sentence-transformers/all-MiniLM-L6-v2", "dim": meta["feature_dim"]}
    (ckpt / "calibrator.json").write_text(json.dumps(meta))
    if bas_py.HAS_MINILM:
        # A MiniLM build reads the encoder and then refuses the dimension this edited file claims.
        with pytest.raises(ValueError, match="encoder model"):
            bas_py.Calibrator.load(ckpt)
        return
    with pytest.raises(ValueError, match=r"no MiniLM encoder .*--features minilm"):
        bas_py.Calibrator.load(ckpt)
    with pytest.raises(ValueError, match=r"no MiniLM encoder .*--features minilm"):
        bas_py.train(records(), tmp_path / "m", encoder="minilm", epochs=1)
    summary = bas_py.train(records(), tmp_path / "h", encoder="hash", hash_dim=64, epochs=2, seed=1)
    assert bas_py.Calibrator.load(tmp_path / "h").metadata()["encoder"]["id"] == "hash"
    assert summary["test_metrics"]["num_records"] == 16
