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


def obs(prompt=INSTRUCTION, tag=0.0, image=None, how=None):
    state = np.zeros(8)
    state[0] = tag
    img = np.zeros((224, 224, 3), np.uint8) if image is None else image
    o = {"observation/image": img, "observation/wrist_image": np.zeros((224, 224, 3), np.uint8), "observation/state": state, "prompt": prompt}
    if how is not None:
        o["stand_in"] = how  # the stand-in upstream's misbehaviour (conftest.StandInOpenPIServer)
    return o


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
    # A ping from the upstream used to fail one request and leave its reply
    # queued, so every later reply answered the previous observation.
    up = StandInOpenPIServer(ping_interval=0.05, ping_timeout=5, delay=0.12)
    p = Proxy(up)
    try:
        policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
        for k in range(8):
            out = policy.infer(obs(tag=float(k)))
            np.testing.assert_allclose(out["actions"], calibrated(up.actions + k), atol=1e-6, err_msg=f"observation {k}")
        assert set(up.observations_per_connection().values()) == {1}, "an upstream connection carried more than one observation"
    finally:
        p.stop()
        up.stop()


def test_an_idle_client_keeps_its_upstream_connection():
    # The upstream drops a connection whose pings go unanswered; the proxy answers them on the
    # connection it opened for the next observation while its client is idle, so that observation
    # still goes on a connection opened before the idle time.
    up = StandInOpenPIServer(ping_interval=0.2, ping_timeout=0.3)
    p = Proxy(up)
    try:
        policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
        policy.infer(obs())
        time.sleep(0.2)
        idle_from = time.monotonic()
        time.sleep(2.0)
        np.testing.assert_allclose(policy.infer(obs(tag=3.0))["actions"], calibrated(up.actions + 3), atol=1e-6)
        (opened,) = [o for _, o, tag in up.log if tag == 3.0]
        assert opened < idle_from, "the upstream dropped the idle connection"
    finally:
        p.stop()
        up.stop()


def test_a_closed_upstream_gives_an_error_frame_then_reconnects(upstream, proxy):
    policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", proxy)
    with pytest.raises(RuntimeError, match="closed the connection.*reconnecting"):
        policy.infer(obs("close"))
    np.testing.assert_allclose(policy.infer(obs(tag=2.0))["actions"], calibrated(upstream.actions + 2), atol=1e-6)
    assert set(upstream.observations_per_connection().values()) == {1}


def test_a_client_that_connects_while_the_upstream_is_down_is_served_once_it_is_up():
    # It used to get a text frame and a close instead of the metadata frame, which openpi-client's
    # constructor unpacks as msgpack: a TypeError, the most common error of the 30 min proxy soak.
    port = free_port()

    class Down:
        pass

    down = Down()
    down.port = port
    p = Proxy(down, "--upstream-timeout", "2")
    try:
        policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
        meta = policy.get_server_metadata()
        assert "connecting to the upstream" in meta["upstream_error"], meta
        assert "bas_proxy" in meta
        with pytest.raises(RuntimeError, match="connecting to the upstream.*will retry"):
            policy.infer(obs(tag=1.0))
        up = StandInOpenPIServer(port=port)
        try:
            np.testing.assert_allclose(policy.infer(obs(tag=3.0))["actions"], calibrated(up.actions + 3), atol=1e-6)
        finally:
            up.stop()
    finally:
        p.stop()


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


def own_replies(policy, up, tags):
    """Each observation tagged k gets the upstream's chunk + k, calibrated: its own reply."""
    for k in tags:
        np.testing.assert_allclose(policy.infer(obs(tag=float(k)))["actions"], calibrated(up.actions + k), atol=1e-6, err_msg=f"observation {k} got another observation's reply")


def test_an_extra_frame_from_the_upstream_never_answers_a_later_observation():
    # After one observation the upstream answered twice, every later observation
    # got the previous one's actions.
    up = StandInOpenPIServer()
    p = Proxy(up)
    try:
        policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
        own_replies(policy, up, [1])
        for k in (2, 10, 20, 30, 40):
            # The first frame is the answer; the second goes nowhere (its connection is closed).
            np.testing.assert_allclose(policy.infer(obs(tag=float(k), how="twice"))["actions"], calibrated(up.actions + k), atol=1e-6)
            own_replies(policy, up, range(k + 1, k + 4))
        assert set(up.observations_per_connection().values()) == {1}
    finally:
        p.stop()
        up.stop()


def test_a_late_extra_frame_never_answers_a_later_observation():
    # The stray frame comes 0.25 s after the answer: while the next observation is upstream (no
    # pause), or while the client is idle and just before its next observation (0.35 s: before
    # the idle poll would have seen it).
    up = StandInOpenPIServer(late=0.25)
    p = Proxy(up)
    try:
        policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
        for k, pause in ((2, 0.0), (10, 0.35), (20, 0.0)):
            np.testing.assert_allclose(policy.infer(obs(tag=float(k), how="late"))["actions"], calibrated(up.actions + k), atol=1e-6)
            time.sleep(pause)
            own_replies(policy, up, range(k + 1, k + 4))
        time.sleep(0.35)
        own_replies(policy, up, [50])
    finally:
        p.stop()
        up.stop()


def test_an_answer_after_the_upstream_timeout_never_answers_a_later_observation():
    up = StandInOpenPIServer(slow=1.0)
    p = Proxy(up, "--upstream-timeout", "0.3")
    try:
        policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
        t = time.monotonic()
        with pytest.raises(RuntimeError, match=r"did not answer within 0.3 s \(--upstream-timeout\).*late answer is never passed on"):
            policy.infer(obs(tag=2.0, how="slow"))
        assert time.monotonic() - t < 1.0, "the client waited for the slow answer"
        own_replies(policy, up, [3])  # while the late answer is still on its way
        time.sleep(1.0)  # and after it came
        own_replies(policy, up, [4, 5])
    finally:
        p.stop()
        up.stop()


def test_pings_do_not_extend_the_upstream_timeout():
    up = StandInOpenPIServer(ping_interval=0.05, ping_timeout=5)
    p = Proxy(up, "--upstream-timeout", "0.5")
    try:
        policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
        t = time.monotonic()
        with pytest.raises(RuntimeError, match=r"did not answer within 0.5 s"):
            policy.infer(obs(tag=1.0, how="hang"))
        assert time.monotonic() - t < 3.0
        own_replies(policy, up, [2, 3])
    finally:
        p.stop()
        up.stop()


CLIENT = """
import sys, numpy as np
from openpi_client import websocket_client_policy
policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", int(sys.argv[1]))
o = {"observation/state": np.zeros(8), "prompt": sys.argv[2], "stand_in": "hang"}
policy.infer(o)
"""


def test_a_client_that_goes_away_while_its_observation_is_upstream_frees_its_slot():
    # A killed client kept its slot for as long as the upstream did not answer.
    import sys

    up = StandInOpenPIServer()
    p = Proxy(up, "--max-clients", "1", "--upstream-timeout", "600")
    try:
        gone = subprocess.Popen([sys.executable, "-c", CLIENT, str(p.port), INSTRUCTION])
        deadline = time.time() + 20
        while up.hanging == 0:
            assert time.time() < deadline and gone.poll() is None, "the client's observation never reached the upstream"
            time.sleep(0.05)
        gone.kill()
        gone.wait()
        deadline = time.time() + 3
        while True:
            try:
                policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port)
                break
            except websockets.exceptions.InvalidStatus:
                assert time.time() < deadline, "the killed client's slot was not freed"
                time.sleep(0.05)
        own_replies(policy, up, [1, 2])
    finally:
        p.stop()
        up.stop()


def test_idle_tcp_connections_do_not_shut_a_real_client_out(upstream):
    # With --token, plain TCP connections that send nothing took --max-clients
    # slots for 10 s each. Now they are in their handshake, 8 at most (a newer one closes the
    # oldest), closed at 2 s, and only an authorised handshake takes a slot.
    import os
    import socket

    p = Proxy(upstream, "--max-clients", "2", env={**os.environ, "BAS_PROXY_TOKEN": "s3cret"})
    idle = []
    try:
        for _ in range(20):
            idle.append(socket.create_connection(("127.0.0.1", p.port)))
        time.sleep(0.2)
        t = time.monotonic()
        a = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port, api_key="s3cret")
        b = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port, api_key="s3cret")
        assert time.monotonic() - t < 1.5, "the real clients waited for the idle connections to expire"
        assert a.infer(obs())["actions"].shape == (10, 7) and b.infer(obs())["actions"].shape == (10, 7)
        # The two slots are the real clients': a third is told so.
        with pytest.raises(websockets.exceptions.InvalidStatus, match="503"):
            websocket_client_policy.WebsocketClientPolicy("127.0.0.1", p.port, api_key="s3cret")
        # A connection that trickles its handshake is closed at the deadline all the same.
        slow = socket.create_connection(("127.0.0.1", p.port))
        slow.settimeout(5)
        t = time.monotonic()
        closed = False
        for ch in b"GET / HTTP/1.1\r\nHost: x\r\n":
            try:
                slow.send(bytes([ch]))
            except OSError:
                closed = True
                break
            time.sleep(0.2)
            if time.monotonic() - t > 4:
                break
        if not closed:
            slow.setblocking(False)
            try:
                closed = slow.recv(1) == b""
            except BlockingIOError:
                closed = False
            except OSError:
                closed = True
        assert closed and time.monotonic() - t < 4, "a trickled handshake held its connection past --handshake-timeout"
        # The idle ones were closed by the proxy, none of them ever a client.
        for s in idle:
            s.settimeout(5)
            assert s.recv(1) == b"", "an idle connection was not closed"
        assert a.infer(obs())["actions"].shape == (10, 7)
    finally:
        for s in idle:
            s.close()
        p.stop()


def test_a_non_msgpack_upstream_reply_is_reported_as_such(upstream, proxy):
    policy = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", proxy)
    with pytest.raises(RuntimeError, match="the upstream's response is not msgpack-numpy"):
        policy.infer(obs(how="garbage"))
    own_replies(policy, upstream, [1])


@pytest.mark.parametrize("flag,value,want", [
    ("--upstream-timeout", "0", "--upstream-timeout 0: expected seconds above 0"),
    ("--upstream-timeout", "nan", "--upstream-timeout NaN: expected seconds above 0"),
    ("--handshake-timeout", "61", "--handshake-timeout 61: expected seconds above 0, at most 60"),
    ("--max-handshakes", "0", "--max-handshakes 0: expected 1..=1024"),
])
def test_proxy_limits_are_checked_at_start(flag, value, want):
    r = subprocess.run([str(BAS), "proxy", "--upstream", "ws://127.0.0.1:9", "--listen", "127.0.0.1:0", "--checkpoint", str(CHECKPOINT), flag, value], capture_output=True, text=True, timeout=30)
    assert r.returncode != 0 and want in r.stderr, r.stderr
