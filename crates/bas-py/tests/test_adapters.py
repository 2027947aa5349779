import numpy as np
import pytest
from openpi_client import base_policy

import bas_py
import bas_py.lerobot
import bas_py.openpi
from conftest import CHECKPOINT, INSTRUCTION, chunk


class StandInPolicy:
    """A stand-in openpi policy (named as such): infer(obs) -> {"actions": [10, 7] float64}."""

    def __init__(self):
        self.calls = 0
        self.resets = 0

    def infer(self, obs):
        self.calls += 1
        return {"actions": chunk(self.calls).astype(np.float64), "policy_timing": {"infer_ms": 1.0}}

    def reset(self):
        self.resets += 1


@pytest.fixture(scope="module")
def cal():
    return bas_py.Calibrator.load(CHECKPOINT)


def test_openpi_adapter_is_a_base_policy_and_calibrates_actions(cal):
    inner = StandInPolicy()
    policy = bas_py.openpi.CalibratedPolicy(inner, cal)
    assert isinstance(policy, base_policy.BasePolicy)
    obs = {"observation/image": np.zeros((224, 224, 3), np.uint8), "observation/state": np.zeros(8), "prompt": INSTRUCTION}
    out = policy.infer(obs)
    want = cal.calibrate(chunk(1), INSTRUCTION).action
    assert out["actions"].dtype == np.float64 and out["actions"].shape == (10, 7)
    np.testing.assert_allclose(out["actions"], want, atol=1e-7)
    assert out["policy_timing"] == {"infer_ms": 1.0}  # the inner policy's keys are kept
    assert out["bas_trace"]["mode"] == "core" and set(out["bas_timing"]) == {"base", "calibration", "end_to_end"}
    policy.reset()
    assert inner.resets == 1
    with pytest.raises(KeyError, match="prompt"):
        policy.infer({"observation/state": np.zeros(8)})
    with pytest.raises(TypeError, match="infer"):
        bas_py.openpi.CalibratedPolicy(object(), cal)


class StandInLeRobotPolicy:
    """A stand-in with LeRobot's policy interface (named as such; lerobot itself is not installed
    in CI): predict_action_chunk(batch) -> [B, chunk, dim], select_action pops a queue,
    config.n_action_steps."""

    class config:
        n_action_steps = 5

    def __init__(self):
        self.predicted = 0

    def predict_action_chunk(self, batch):
        self.predicted += 1
        b = batch["observation.state"].shape[0]
        return np.stack([chunk(self.predicted + k) for k in range(b)])

    def reset(self):
        self.predicted = 0


def test_lerobot_adapter_calibrates_chunks_and_serves_its_queue(cal):
    inner = StandInLeRobotPolicy()
    policy = bas_py.lerobot.CalibratedPolicy(inner, cal)
    batch = {"observation.state": np.zeros((2, 8), np.float32), "task": [INSTRUCTION, "pick up the ketchup and place it in the basket"]}
    chunks = policy.predict_action_chunk(batch)
    assert chunks.shape == (2, 10, 7)
    np.testing.assert_allclose(chunks[0], cal.calibrate(chunk(1), INSTRUCTION).action, atol=1e-7)
    np.testing.assert_allclose(chunks[1], cal.calibrate(chunk(2), "pick up the ketchup and place it in the basket").action, atol=1e-7)
    # select_action: one predicted chunk serves n_action_steps steps, then a new one is predicted.
    inner.reset()
    policy.reset()
    first = [policy.select_action(batch) for _ in range(5)]
    assert inner.predicted == 1 and first[0].shape == (2, 7)
    policy.select_action(batch)
    assert inner.predicted == 2
    with pytest.raises(KeyError, match="task"):
        policy.predict_action_chunk({"observation.state": np.zeros((1, 8))})
    with pytest.raises(ValueError, match="1 task strings for a batch of 2"):
        policy.predict_action_chunk({"observation.state": np.zeros((2, 8)), "task": [INSTRUCTION]})


def test_the_adapters_hint_a_cadence_server_before_each_chunk_after_the_first(request, cal):
    from conftest import Serve

    s = Serve(f"pytest/{__import__('os').getpid()}/{request.node.name}", "--wait", "cadence")
    try:
        client = bas_py.Client(s.service)
        # A hint alone is answered by nothing, and the next chunk is calibrated as always.
        client.prepare(0.005)
        np.testing.assert_array_equal(client.calibrate(chunk(1), INSTRUCTION).action, cal.calibrate(chunk(1), INSTRUCTION).action)
        assert client.info()["prepare_hints"] == 1
        with pytest.raises(ValueError, match="non-negative"):
            client.prepare(-1.0)
        with pytest.raises(TypeError, match="seconds"):
            client.prepare("soon")
        # The openpi adapter times its inner policy and hints from the second chunk on.
        policy = bas_py.openpi.CalibratedPolicy(StandInPolicy(), client)
        obs = {"observation/state": np.zeros(8), "prompt": INSTRUCTION}
        outs = [policy.infer(obs)["actions"] for _ in range(3)]
        for k, out in enumerate(outs, start=1):
            np.testing.assert_allclose(out, cal.calibrate(chunk(k), INSTRUCTION).action, atol=1e-7)
        assert client.info()["prepare_hints"] == 1 + 2
        # In process there is nothing to wake: no hint, no error.
        bas_py.openpi.CalibratedPolicy(StandInPolicy(), cal).infer(obs)
    finally:
        s.stop()
