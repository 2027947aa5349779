import subprocess
import time

import numpy as np
import pytest
import websockets
from openpi_client import websocket_client_policy

import bas_py
from conftest import BAS, CHECKPOINT, INSTRUCTION, BasProcess, StandInOpenPIServer


def free_port():
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Proxy(BasProcess):
    """A running `bas proxy` in front of `upstream`."""

    def __init__(self, upstream, *extra, env=None):
        self.port = free_port()
        super().__init__(["proxy", "--upstream", f"ws://127.0.0.1:{upstream.port}", "--listen", f"127.0.0.1:{self.port}", "--checkpoint", str(CHECKPOINT), *extra], "proxying", env)


@pytest.fixture
def proxy(upstream):
    p = Proxy(upstream)
    yield p.port
    p.stop()


def obs(prompt=INSTRUCTION, tag=0.0, image=None):
    state = np.zeros(8)
    state[0] = tag
    img = np.zeros((224, 224, 3), np.uint8) if image is None else image
    return {"observation/image": img, "observation/wrist_image": np.zeros((224, 224, 3), np.uint8), "observation/state": state, "prompt": prompt}


def calibrated(actions):
    return bas_py.Calibrator.load(CHECKPOINT).calibrate(actions.astype(np.float32), INSTRUCTION).action


def test_unchanged_openpi_client_gets_calibrated_actions(upstream, proxy):
    policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", proxy)
    meta = policy.get_server_metadata()
    assert meta["policy"] == "stand-in" and "bas_proxy" in meta
    out = policy.infer(obs())
    assert out["actions"].dtype == np.float64  # the upstream's dtype is kept
    np.testing.assert_allclose(out["actions"], calibrated(upstream.actions), atol=1e-7)
    assert out["server_timing"] == {"infer_ms": 0.0}
    assert out["bas_timing"]["end_to_end"] > 0
    # Errors come back as text frames, which openpi-client raises.
    with pytest.raises(RuntimeError, match="told to fail"):
        policy.infer(obs("fail"))
    with pytest.raises(RuntimeError, match="prompt` is empty"):
        policy.infer(obs("   "))
    assert policy.infer(obs())["actions"].shape == (10, 7)


def test_replies_stay_with_their_observation_while_the_upstream_pings():
    # Issue 13 item 2: a ping from the upstream used to fail one request and leave its reply
    # queued, so every later reply answered the previous observation.
    up = StandInOpenPIServer(ping_interval=0.05, ping_timeout=5, delay=0.12)
    p = Proxy(up)
    try:
        policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
        connections = up.connections  # the proxy's check at start, and this client's
        for k in range(8):
            out = policy.infer(obs(tag=float(k)))
            np.testing.assert_allclose(out["actions"], calibrated(up.actions + k), atol=1e-6, err_msg=f"observation {k}")
        assert up.connections == connections
    finally:
        p.stop()
        up.stop()


def test_an_idle_client_keeps_its_upstream_connection():
    # The upstream drops a connection whose pings go unanswered; the proxy answers them while its
    # client is idle, so the client's next observation still works on the same connection.
    up = StandInOpenPIServer(ping_interval=0.2, ping_timeout=0.3)
    p = Proxy(up)
    try:
        policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
        connections = up.connections
        policy.infer(obs())
        time.sleep(2.0)
        np.testing.assert_allclose(policy.infer(obs(tag=3.0))["actions"], calibrated(up.actions + 3), atol=1e-6)
        assert up.connections == connections, "the upstream dropped the idle connection"
    finally:
        p.stop()
        up.stop()


def test_a_closed_upstream_gives_an_error_frame_then_reconnects(upstream, proxy):
    policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", proxy)
    connections = upstream.connections
    with pytest.raises(RuntimeError, match="closed the connection.*reconnecting"):
        policy.infer(obs("close"))
    np.testing.assert_allclose(policy.infer(obs(tag=2.0))["actions"], calibrated(upstream.actions + 2), atol=1e-6)
    assert upstream.connections == connections + 1


def test_the_token_is_required_when_set(upstream):
    import os

    p = Proxy(upstream, env={**os.environ, "BAS_PROXY_TOKEN": "s3cret"})
    try:
        with pytest.raises(websockets.exceptions.InvalidStatus, match="401"):
            websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
        with pytest.raises(websockets.exceptions.InvalidStatus, match="401"):
            websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port, api_key="wrong")
        policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port, api_key="s3cret")
        assert policy.infer(obs())["actions"].shape == (10, 7)
    finally:
        p.stop()


def test_clients_beyond_the_limit_get_503_and_a_free_slot_is_reused(upstream):
    p = Proxy(upstream, "--max-clients", "1")
    try:
        first = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
        with pytest.raises(websockets.exceptions.InvalidStatus, match="503"):
            websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
        first._ws.close()
        deadline = time.time() + 5
        while True:
            try:
                second = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
                break
            except websockets.exceptions.InvalidStatus:
                assert time.time() < deadline, "the closed client's slot was never freed"
                time.sleep(0.05)
        assert second.infer(obs())["actions"].shape == (10, 7)
    finally:
        p.stop()


def test_a_message_over_the_limit_is_answered_with_an_error_and_a_close(upstream):
    p = Proxy(upstream, "--max-message-mib", "1")
    try:
        policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
        big = np.zeros((1024, 1024, 3), np.uint8)  # 3 MiB
        with pytest.raises(RuntimeError, match="--max-message-mib"):
            policy.infer(obs(image=big))
        with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
            policy._ws.recv(timeout=5)
        assert closed.value.rcvd.code == 1009
        # The proxy keeps serving others.
        assert websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port).infer(obs())["actions"].shape == (10, 7)
    finally:
        p.stop()


def test_bad_upstream_urls_are_refused_at_start():
    r = subprocess.run([str(BAS), "proxy", "--upstream", "wss://example.org:443", "--listen", "127.0.0.1:0", "--checkpoint", str(CHECKPOINT)], capture_output=True, text=True, timeout=30)
    assert r.returncode != 0 and "expected ws://HOST:PORT" in r.stderr, r.stderr


def test_proxy_added_latency(upstream, proxy):
    direct = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", upstream.port)
    via = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", proxy)
    o = obs()

    def p50(policy):
        for _ in range(20):
            policy.infer(o)
        ts = []
        for _ in range(200):
            t = time.perf_counter_ns()
            policy.infer(o)
            ts.append((time.perf_counter_ns() - t) / 1e3)
        return float(np.median(ts))

    d, v = p50(direct), p50(via)
    print(f"openpi round trip p50: direct {d:.0f} us, through bas proxy {v:.0f} us, added {v - d:.0f} us")
    assert v > 0 and d > 0
