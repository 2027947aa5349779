"""The user's policy: an openpi-protocol websocket server, or an object in this process.

Whatever it is, what comes back is checked before a row of it reaches the arm: a dict with an
``actions`` array of shape (H, 7) (or (7,)), finite numbers. A server that fails, dies or sends
something else stops the campaign with an error naming what was wrong; episodes already
written stay written.
"""

from __future__ import annotations

import importlib
import threading
import time
import urllib.error
import urllib.request
from typing import Any, Dict
from urllib.parse import urlparse

import numpy as np

ACTION_DIM = 7
#: How long to wait for a server's /healthz before giving up (s).
CONNECT_TIMEOUT_S = 60.0
#: How long one inference may take before the campaign stops (s): generous, a JAX policy compiles
#: on its first call.
INFER_TIMEOUT_S = 300.0


class PolicyError(RuntimeError):
    """The policy failed, went away, or answered something that is not an action chunk."""


def check_actions(out: Any, where: str) -> np.ndarray:
    """The (H, 7) float32 chunk in a policy's answer, or a PolicyError saying what is wrong."""
    if not isinstance(out, dict) or "actions" not in out:
        got = sorted(out) if isinstance(out, dict) else type(out).__name__
        raise PolicyError(f"{where}: the policy's answer has no 'actions' (got {got}); expected a dict with 'actions' of shape (H, {ACTION_DIM})")
    a = np.asarray(out["actions"])
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != ACTION_DIM or a.shape[0] < 1:
        raise PolicyError(f"{where}: 'actions' has shape {a.shape}; expected (H, {ACTION_DIM}) with H >= 1 (LIBERO's 7-d OSC delta pose and gripper)")
    if not np.issubdtype(a.dtype, np.number):
        raise PolicyError(f"{where}: 'actions' has dtype {a.dtype}; expected numbers")
    a = a.astype(np.float32)
    if not np.all(np.isfinite(a)):
        raise PolicyError(f"{where}: 'actions' holds NaN or infinity")
    return a


class WebsocketPolicy:
    """A policy behind openpi's websocket protocol (openpi-client as the client)."""

    def __init__(self, url: str, connect_timeout: float = CONNECT_TIMEOUT_S, infer_timeout: float = INFER_TIMEOUT_S):
        if not infer_timeout > 0:
            raise PolicyError(f"infer timeout {infer_timeout}: expected seconds > 0")
        self.infer_timeout = infer_timeout
        u = urlparse(url)
        if u.scheme not in ("ws", "wss") or not u.hostname or not u.port:
            raise PolicyError(f"policy address {url!r}: expected ws://HOST:PORT")
        self.url = url
        health = f"{'https' if u.scheme == 'wss' else 'http'}://{u.hostname}:{u.port}/healthz"
        deadline = time.monotonic() + connect_timeout
        last = None
        while True:
            try:
                with urllib.request.urlopen(health, timeout=2.0) as r:
                    if r.status == 200:
                        break
            except (urllib.error.URLError, OSError) as e:
                last = e
            if time.monotonic() > deadline:
                raise PolicyError(f"no policy server answered at {url} within {connect_timeout:.0f} s ({health}: {last})")
            time.sleep(0.2)
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        try:
            self._client = WebsocketClientPolicy(host=u.hostname, port=u.port)
        except OSError as e:
            raise PolicyError(f"policy server at {url}: {e}") from None
        self.metadata = self._client.get_server_metadata()

    def _call(self, obs: Dict) -> Dict:
        """openpi-client's infer, on a daemon thread: its recv has no timeout, so a call that
        overruns is given up on (and cannot hold the process at exit)."""
        out: list = []

        def call():
            try:
                out.append((True, self._client.infer(obs)))
            except BaseException as e:  # handed to the caller's thread
                out.append((False, e))

        t = threading.Thread(target=call, daemon=True)
        t.start()
        t.join(self.infer_timeout)
        if not out:
            raise PolicyError(f"the policy server at {self.url} gave no answer within {self.infer_timeout:g} s (--infer-timeout)")
        ok, value = out[0]
        if not ok:
            raise value
        return value

    def infer(self, obs: Dict) -> Dict:
        import websockets.exceptions

        try:
            return self._call(obs)
        except PolicyError:
            raise
        except RuntimeError as e:
            # openpi's server sends its traceback as a text frame; its last line is the error.
            last = str(e).strip().splitlines()[-1] if str(e).strip() else "no message"
            raise PolicyError(f"the policy server at {self.url} failed: {last}") from None
        except (websockets.exceptions.ConnectionClosed, OSError) as e:
            raise PolicyError(f"the policy server at {self.url} went away ({e})") from None

    def reset(self) -> None:
        self._client.reset()


class InProcessPolicy:
    """``module:attr``: an object with ``infer(obs) -> {"actions": ...}``, or a callable making one."""

    def __init__(self, spec: str):
        mod, _, attr = spec.partition(":")
        if not mod or not attr:
            raise PolicyError(f"in-process policy {spec!r}: expected MODULE:ATTR")
        obj = getattr(importlib.import_module(mod), attr)
        self.inner = obj() if callable(obj) and not hasattr(obj, "infer") else obj
        if not hasattr(self.inner, "infer"):
            raise PolicyError(f"{spec}: has no infer(obs) method")
        self.url = spec

    def infer(self, obs: Dict) -> Dict:
        return self.inner.infer(obs)

    def reset(self) -> None:
        if hasattr(self.inner, "reset"):
            self.inner.reset()


def connect(spec: str, connect_timeout: float = CONNECT_TIMEOUT_S, infer_timeout: float = INFER_TIMEOUT_S):
    """``ws://HOST:PORT`` or ``MODULE:ATTR``."""
    if spec.startswith(("ws://", "wss://")):
        return WebsocketPolicy(spec, connect_timeout, infer_timeout)
    return InProcessPolicy(spec)
