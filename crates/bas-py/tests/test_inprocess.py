
import numpy as np
import pytest

import bas_py
from conftest import CHECKPOINT, INSTRUCTION, chunk


@pytest.fixture(scope="module")
def cal():
    return bas_py.Calibrator.load(CHECKPOINT)


def test_calibrates_a_chunk(cal):
    base = chunk(1)
    r = cal.calibrate(base, INSTRUCTION)
    assert r.action.shape == (10, 7) and r.action.dtype == np.float32
    assert not np.array_equal(r.action, base)
    assert np.abs(r.action - base).max() <= 0.35 + 1e-6  # the trust region, |a_br - a0| <= delta
    assert r.trace["mode"] == "core" and r.trace["residual_norm"] > 0
    frozen = cal.calibrate(base, INSTRUCTION, mode="frozen")
    assert np.array_equal(frozen.action, base)
    one = cal.calibrate(base[0], INSTRUCTION)
    assert one.action.shape == (7,)
    np.testing.assert_allclose(one.action, r.action[0], atol=1e-6)


def test_metadata_names_the_checkpoint(cal):
    m = cal.metadata()
    assert m["encoder"]["id"] == "bow" and m["action_space"] == "libero_env" and m["layout"] == "per_step"


def test_features_from_the_carrier_must_fit_the_encoder(cal):
    dim = cal.metadata()["feature_dim"]
    z = np.zeros(dim, np.float32)
    assert cal.calibrate(chunk(2), features=z).action.shape == (10, 7)
    with pytest.raises(ValueError, match=f"expected {dim} dims, got 3 dims"):
        cal.calibrate(chunk(2), features=np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="not both"):
        cal.calibrate(chunk(2), INSTRUCTION, features=z)


@pytest.mark.parametrize(
    "base, exc, message",
    [
        (chunk(0).astype(np.float64), TypeError, "dtype float32, got float64"),
        (chunk(0).tolist(), TypeError, "numpy.ndarray of float32, got list"),
        (np.zeros((2, 3, 7), np.float32), ValueError, "1 or 2 dimensions"),
        (np.zeros((10, 6), np.float32), ValueError, "expected 7"),
        (np.full((10, 7), np.nan, np.float32), ValueError, "NaN"),
    ],
)
def test_bad_arrays_raise_clear_errors(cal, base, exc, message):
    with pytest.raises(exc, match=message):
        cal.calibrate(base, INSTRUCTION)


def test_bad_arguments_raise_clear_errors(cal):
    with pytest.raises(ValueError, match="unknown mode 'fast'"):
        cal.calibrate(chunk(0), INSTRUCTION, mode="fast")
    with pytest.raises(TypeError, match="instruction must be a str"):
        cal.calibrate(chunk(0), 42)
    with pytest.raises(ValueError, match="mode pres needs probe_action"):
        cal.calibrate(chunk(0), INSTRUCTION, mode="pres")
    with pytest.raises(ValueError, match="probe_action must have the base's shape"):
        cal.calibrate(chunk(0), INSTRUCTION, mode="pres", probe_action=np.zeros((3, 7), np.float32))
    with pytest.raises(ValueError, match="visual must be a dict"):
        cal.calibrate(chunk(0), INSTRUCTION, mode="pres", probe_action=chunk(1), visual={"mid": np.zeros(3, np.float32)})
    with pytest.raises(ValueError, match="calibrator.json"):
        bas_py.Calibrator.load("/nonexistent/checkpoint")


def test_pres_mode_blends_toward_the_probe_action(cal):
    base, probe = chunk(0), chunk(0) + np.float32(0.05)
    vis = {"mid": np.zeros(16, np.float32), "late": np.ones(16, np.float32), "probe_mid": np.full(16, 0.2, np.float32), "probe_late": np.ones(16, np.float32)}
    r = cal.calibrate(base, INSTRUCTION, mode="pres", probe_action=probe, visual=vis)
    w = r.trace["fusion_weight"]
    assert r.trace["probe_used"] and 0 < w <= 0.25
    np.testing.assert_allclose(r.action, (1 - w) * base + w * probe, atol=1e-6)


def test_probe_keeps_the_mask_exactly(cal):
    img = np.random.default_rng(0).integers(0, 256, (64, 48, 3), dtype=np.uint8)
    mask = np.zeros((64, 48), np.uint8)
    mask[10:30, 5:20] = 1
    view = cal.probe(img, mask)
    assert view.shape == img.shape and view.dtype == np.uint8
    assert np.array_equal(view[mask > 0], img[mask > 0])
    assert not np.array_equal(view[mask == 0], img[mask == 0])
    ids = np.arange(64 * 48, dtype=np.uint32).reshape(64, 48) % 4
    by_id = cal.probe(img, ids, ids=[1, 3], reference=True)
    keep = (ids == 1) | (ids == 3)
    assert np.array_equal(by_id[keep], img[keep])
    with pytest.raises(TypeError, match=r"uint8 numpy array of shape \(H, W, 3\)"):
        cal.probe(img.astype(np.float32))
    with pytest.raises(ValueError, match="mask must be a numpy array of shape"):
        cal.probe(img, np.zeros((3, 3), np.uint8))
