import threading
import time

import numpy as np
import pytest

import bas_py
from conftest import CHECKPOINT, INSTRUCTION, chunk


def test_service_and_in_process_give_identical_results(serve):
    client = bas_py.Client(serve.service)
    cal = bas_py.Calibrator.load(CHECKPOINT)
    for seed, mode in [(1, "core"), (2, "frozen"), (3, "random")]:
        base = chunk(seed)
        a = client.calibrate(base, INSTRUCTION, mode=mode, chunk_index=seed)
        b = cal.calibrate(base, INSTRUCTION, mode=mode, chunk_index=seed)
        assert np.array_equal(a.action, b.action), mode
        assert a.trace["mode"] == mode
    img = np.random.default_rng(1).integers(0, 256, (224, 224, 3), dtype=np.uint8)
    mask = (np.arange(224 * 224).reshape(224, 224) % 3 == 0).astype(np.uint8)
    assert np.array_equal(client.probe(img, mask), cal.probe(img, mask))
    info = client.info()
    assert info["protocol_version"] == 2 and info["sections_copied"] == 0 and info["checkpoint"]["encoder"] == "bow"
    assert info["requests_served"] >= 4


def test_server_errors_arrive_as_value_errors(serve):
    client = bas_py.Client(serve.service)
    with pytest.raises(ValueError, match="expected 7"):
        client.calibrate(np.zeros((10, 6), np.float32), INSTRUCTION)
    with pytest.raises(ValueError, match="NaN"):
        client.calibrate(np.full((10, 7), np.nan, np.float32), INSTRUCTION)
    with pytest.raises(TypeError, match="float32"):
        client.calibrate(np.zeros((10, 7)), INSTRUCTION)
    # Still serving.
    assert client.calibrate(chunk(0), INSTRUCTION).action.shape == (10, 7)


def test_an_instruction_of_only_whitespace_is_no_instruction(serve):
    # "   " used to be encoded (all-zero features) and calibrated as an unknown
    # instruction; now it is refused as a missing one, as the proxy refuses such a prompt.
    client = bas_py.Client(serve.service)
    for text in ("   ", "\t\n"):
        for mode in ("core", "random"):
            with pytest.raises(ValueError, match="needs an instruction .*only whitespace is none"):
                client.calibrate(chunk(0), text, mode=mode)
    assert np.array_equal(client.calibrate(chunk(0), "  ", mode="frozen").action, chunk(0))  # frozen needs none
    assert client.calibrate(chunk(0), INSTRUCTION).action.shape == (10, 7)


def test_a_service_that_is_down_raises_connection_error_after_the_timeout():
    t = time.perf_counter()
    with pytest.raises(ConnectionError, match="not being served"):
        bas_py.Client("pytest/nobody/home", timeout=0.3)
    assert 0.25 < time.perf_counter() - t < 3
    with pytest.raises(ValueError, match="timeout must be a positive"):
        bas_py.Client("x", timeout=-1)


def test_a_server_that_dies_gives_connection_error_not_timeout_error(serve):
    # docs/python.md promises ConnectionError for a service that is down; a killed
    # server used to look alive to the client until the timeout (TimeoutError).
    client = bas_py.Client(serve.service, timeout=1.0)
    assert client.calibrate(chunk(0), INSTRUCTION).action.shape == (10, 7)
    serve.proc.kill()
    serve.proc.wait()
    t = time.perf_counter()
    with pytest.raises(ConnectionError):
        client.calibrate(chunk(1), INSTRUCTION)
    assert time.perf_counter() - t < 3


def test_the_gil_is_released_while_waiting():
    # While one thread waits on a service that is not there, Python code keeps running.
    counter = {"n": 0}

    def wait():
        with pytest.raises(ConnectionError):
            bas_py.Client("pytest/nobody/gil", timeout=0.5)

    th = threading.Thread(target=wait)
    th.start()
    t0 = time.perf_counter()
    while th.is_alive():
        counter["n"] += 1
    assert time.perf_counter() - t0 > 0.4
    assert counter["n"] > 10_000, counter
