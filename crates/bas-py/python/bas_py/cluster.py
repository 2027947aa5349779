"""Campaigns and training sweeps on a Ray cluster.

``bas eval ... --executor ray`` plans the campaign (``plan.json`` and ``ray/`` in its directory) and
runs this driver; the driver needs Python, ``ray`` and this package, not the ``bas`` binary (the
workers run it)::

    python -m bas_py.cluster eval DIR [--address ADDR] [--workers N] [--shard-episodes K] [--bas PATH]
    python -m bas_py.cluster sweep SWEEP.json [--address ADDR] [--workers N] [--bas PATH]

How a campaign runs:

- the episodes the store lacks are cut into Ray tasks of ``--shard-episodes`` episodes;
- the carrier, the checkpoints, the task files and the serve config travel through Ray's object
  store under the sha256 of their contents and are unpacked once per node into a cache
  (``$BAS_RAY_CACHE``, default ``/tmp/bas-ray-cache``); the worker's ``bas eval-shard`` refuses a
  carrier or checkpoint whose sha256 differs from the plan's;
- each node runs one ``bas serve`` per checkpoint (a ``NodeServers`` actor starts and stops them)
  and its tasks calibrate through it over shared memory;
- rows come back to the driver, which alone appends them to ``episodes.jsonl``: a key it already
  holds is dropped, so a task that Ray reruns after losing its worker counts each episode once,
  and the campaign resumes like a local one.

On a worker, ``bas`` is ``$BAS_EXE``, else the driver's ``--bas`` path when it exists there, else
``bas`` on ``PATH``.
"""

from __future__ import annotations

import argparse
import ctypes
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Tuple

__all__ = ["run_campaign", "run_sweep", "pack", "unpack"]

# Attempts per task before the campaign stops (Ray itself also reruns a task whose worker died).
ATTEMPTS = 3


def _ray():
    try:
        import ray  # noqa: PLC0415 (only the cluster path needs it)
    except ImportError as e:
        raise SystemExit(f"bas_py.cluster needs Ray: pip install 'ray==2.*' ({e})") from e
    return ray


# --- files by content hash -------------------------------------------------------------------


def pack(path: Path) -> Tuple[str, Dict[str, Any]]:
    """A file or directory tree as ``(sha256, {"kind", "files": {relative name: bytes}})``."""
    path = Path(path)
    if path.is_file():
        files = {path.name: path.read_bytes()}
        kind = "file"
    elif path.is_dir():
        files = {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}
        kind = "dir"
    else:
        raise FileNotFoundError(f"{path}: the campaign needs it on the driver (no such file or directory)")
    return _digest(kind, files), {"kind": kind, "files": files}


def _digest(kind: str, files: Dict[str, bytes]) -> str:
    h = hashlib.sha256(kind.encode())
    for name in sorted(files):
        data = files[name]
        h.update(len(name).to_bytes(8, "little") + name.encode())
        h.update(len(data).to_bytes(8, "little") + data)
    return h.hexdigest()


def unpack(digest: str, content: Dict[str, Any], cache: Optional[Path] = None) -> Path:
    """Where ``content`` is on this machine: unpacked once into the cache under its digest
    (checked), then reused. A file comes back as its path, a directory as the directory."""
    cache = Path(cache or os.environ.get("BAS_RAY_CACHE", "/tmp/bas-ray-cache"))
    dest = cache / digest
    if not dest.exists():
        if _digest(content["kind"], content["files"]) != digest:
            raise ValueError(f"shipped files do not match their sha256 {digest}: refused")
        cache.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{digest[:12]}-", dir=cache))
        for name, data in content["files"].items():
            p = tmp / name
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
        try:
            os.rename(tmp, dest)
        except OSError:  # another worker unpacked it first
            shutil.rmtree(tmp, ignore_errors=True)
    if content["kind"] == "file":
        return dest / next(iter(content["files"]))
    return dest


def _materialise(shipped: Dict[str, Tuple[str, Any]]) -> Dict[str, Path]:
    ray = _ray()
    return {path: unpack(digest, ray.get(ref)) for path, (digest, ref) in shipped.items()}


def _bas(driver_bas: Optional[str]) -> str:
    for c in (os.environ.get("BAS_EXE"), driver_bas):
        if c and Path(c).exists():
            return c
    found = shutil.which("bas")
    if not found:
        raise RuntimeError("no bas executable on this Ray node: set $BAS_EXE or put bas on PATH")
    return found


def _die_with_parent():
    # A bas child of a lost Ray worker stops with it instead of running on unheard.
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


# --- what runs on the workers ----------------------------------------------------------------


class NodeServers:
    """One ``bas serve`` per checkpoint on this node, for the node's tasks."""

    def __init__(self, bas: Optional[str], checkpoints: Dict[str, Tuple[str, Any]], config: Optional[Tuple[str, Any]], tag: str):
        exe = _bas(bas)
        local = _materialise(checkpoints)
        extra = ["--max-clients", "64"]
        if config is not None:
            extra += ["--config", str(_materialise({"config": config})["config"])]
        self.procs = []
        self.names = {}
        for k, (path, where) in enumerate(sorted(local.items())):
            name = f"bas/ray-{tag}-{os.getpid()}-{k}"
            self.procs.append(
                subprocess.Popen(
                    [exe, "serve", "--service", name, "--checkpoint", str(where), *extra],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                    preexec_fn=_die_with_parent,
                )
            )
            self.names[path] = name

    def services(self) -> Dict[str, str]:
        return dict(self.names)

    def stop(self) -> None:
        for p in self.procs:
            p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


def run_shard(bas: Optional[str], plan: str, options: str, keys: List[dict], shipped: Dict[str, Tuple[str, Any]], services: Dict[str, str]) -> List[str]:
    """Runs ``keys`` with ``bas eval-shard`` and returns its rows (JSON lines)."""
    exe = _bas(bas)
    local = _materialise(shipped)
    with tempfile.TemporaryDirectory(prefix="bas-shard-") as d:
        files = {}
        for name, text in (("plan.json", plan), ("options.json", options), ("keys.json", json.dumps(keys))):
            files[name] = Path(d) / name
            files[name].write_text(text)
        cmd = [exe, "eval-shard", "--plan", str(files["plan.json"]), "--options", str(files["options.json"]), "--keys", str(files["keys.json"])]
        for path, where in local.items():
            cmd += ["--file", f"{path}={where}"]
        for path, name in services.items():
            cmd += ["--service", f"{path}={name}"]
        p = subprocess.run(cmd, capture_output=True, text=True, preexec_fn=_die_with_parent)
    if p.returncode != 0:
        raise RuntimeError(f"bas eval-shard failed ({p.returncode}): {p.stderr.strip()[-2000:]}")
    return [line for line in p.stdout.splitlines() if line.strip()]


# --- the driver ------------------------------------------------------------------------------


def _key(row: dict) -> Tuple:
    return (row["task"], row["condition"], row["arm"], row["seed"], row["episode"])


class Store:
    """The campaign's ``episodes.jsonl``, appended here only: whole lines, each key once. Opened
    with ``bas_py.store``'s rules, `bas eval`'s: only a torn last line is cut (its bytes copied
    aside); a bad line elsewhere, a row outside the plan or a second row for a key stops the
    driver with its line number, nothing deleted."""

    def __init__(self, dir: Path):
        from .store import key_of, open_rows

        self.path = Path(dir) / "episodes.jsonl"
        plan = json.loads((Path(dir) / "plan.json").read_text())
        rows, self.file = open_rows(str(self.path), plan)
        self.done = {key_of(r) for r in rows}

    def append(self, line: str) -> bool:
        """Appends a row unless its key is already held; False when it was a repeat."""
        k = _key(json.loads(line))
        if k in self.done:
            return False
        self.file.write((line.rstrip("\n") + "\n").encode())
        self.file.flush()
        os.fsync(self.file.fileno())
        self.done.add(k)
        return True


def _progress(done: int, total: int, started: float, repeats: int) -> None:
    rate = done / max(time.time() - started, 1e-9)
    msg = f"\rray eval {done}/{total} episodes, {rate:.2f}/s" + (f", {repeats} repeats dropped" if repeats else "")
    sys.stderr.write(msg + ("\n" if done == total else ""))
    sys.stderr.flush()


def _start(ray, address: Optional[str], workers: int) -> bool:
    """Joins ``address`` or starts a local instance with ``workers`` CPUs; True when started here."""
    if address:
        ray.init(address=address, log_to_driver=False)
        return False
    # A small object store: it holds the campaign's files (megabytes), not episodes.
    ray.init(num_cpus=max(workers, 1), include_dashboard=False, log_to_driver=False, object_store_memory=256 << 20)
    return True


def run_campaign(dir: Path, address: Optional[str] = None, workers: int = 2, shard_episodes: int = 4, bas: Optional[str] = None) -> int:
    """Runs what the campaign in ``dir`` lacks on Ray; returns the episodes appended."""
    ray = _ray()
    dir = Path(dir)
    meta = dir / "ray"
    for f in ("options.json", "keys.json", "paths.json"):
        if not (meta / f).exists():
            raise SystemExit(f"{meta / f} is missing: plan the campaign with `bas eval ... --executor ray --out {dir}`")
    plan = (dir / "plan.json").read_text()
    options = (meta / "options.json").read_text()
    keys = json.loads((meta / "keys.json").read_text())
    paths = json.loads((meta / "paths.json").read_text())
    store = Store(dir)
    todo = [k for k in keys if _key(k) not in store.done]
    total, appended, repeats = len(keys), 0, 0
    if not todo:
        return 0
    shards: List[List[dict]] = []
    per = max(shard_episodes, 1)
    for i in range(0, len(todo), per):
        shards.append(todo[i : i + per])

    started_here = _start(ray, address, workers)
    actors = []
    try:
        shipped = {p["path"]: pack(Path(p["local"])) for p in paths}
        shipped = {path: (digest, ray.put(content)) for path, (digest, content) in shipped.items()}
        plan_obj = json.loads(plan)
        checkpoints = sorted({a["checkpoint"] for a in plan_obj["arms"] if a.get("checkpoint")})
        opts = json.loads(options)
        backend, config_path = opts.get("backend", "Service"), opts.get("serve_config")
        node_ids = [n["NodeID"] for n in ray.nodes() if n.get("Alive")]
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy  # noqa: PLC0415

        servers_cls = ray.remote(num_cpus=0)(NodeServers)
        shard_fn = ray.remote(num_cpus=1, max_retries=ATTEMPTS)(run_shard)
        services: Dict[str, Dict[str, str]] = {}
        tag = f"{os.getpid()}"
        for node in node_ids:
            if backend != "Service" or not checkpoints:
                services[node] = {}
                continue
            a = servers_cls.options(scheduling_strategy=NodeAffinitySchedulingStrategy(node, soft=False)).remote(
                bas, {c: shipped[c] for c in checkpoints}, shipped.get(config_path) if config_path else None, tag
            )
            actors.append(a)
            services[node] = ray.get(a.services.remote())

        started = time.time()
        pending = list(range(len(shards)))
        attempts = [0] * len(shards)
        in_flight: Dict[Any, Tuple[int, str]] = {}
        next_node = 0
        _progress(total - len(todo), total, started, 0)
        while pending or in_flight:
            while pending and len(in_flight) < max(workers, 1):
                s = pending.pop(0)
                node = node_ids[next_node % len(node_ids)]
                next_node += 1
                attempts[s] += 1
                ref = shard_fn.options(scheduling_strategy=NodeAffinitySchedulingStrategy(node, soft=True)).remote(
                    bas, plan, options, shards[s], shipped, services[node]
                )
                in_flight[ref] = (s, node)
            ready, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in ready:
                s, node = in_flight.pop(ref)
                try:
                    lines = ray.get(ref)
                except Exception as e:  # a lost worker Ray could not recover, or a failed shard
                    if attempts[s] >= ATTEMPTS:
                        raise RuntimeError(f"a task of {len(shards[s])} episodes failed {attempts[s]} times: {e}") from e
                    pending.insert(0, s)
                    continue
                for line in lines:
                    if store.append(line):
                        appended += 1
                    else:
                        repeats += 1
                _progress(len(store.done), total, started, repeats)
        return appended
    finally:
        for a in actors:
            try:
                ray.get(a.stop.remote(), timeout=20)
            except Exception:  # the node is gone; its servers die with their actor
                pass
        if started_here:
            ray.shutdown()


def run_sweep(configs: List[dict], address: Optional[str] = None, workers: int = 2, bas: Optional[str] = None) -> List[dict]:
    """Runs ``bas`` commands (training configurations) as Ray tasks. Each config is
    ``{"name": ..., "args": ["train", ...], "cpus": 1}``; paths in ``args`` are read and written
    on the worker, so a multi-node sweep needs a shared filesystem (one node: the driver's
    working directory). Returns each config's name, exit code, wall time and a few lines of output
    (a failure's first lines of stderr, a success's last lines of stdout)."""
    ray = _ray()
    cwd = os.getcwd()

    def one(config: dict) -> dict:
        exe = _bas(bas)
        t = time.time()
        p = subprocess.run([exe, *config["args"]], cwd=cwd, capture_output=True, text=True, preexec_fn=_die_with_parent)
        # A failure's message opens its stderr (a backtrace may follow); a success ends its stdout.
        tail = p.stderr.strip().splitlines()[:5] if p.returncode else p.stdout.strip().splitlines()[-5:]
        return {"name": config["name"], "returncode": p.returncode, "wall_s": round(time.time() - t, 1), "tail": tail}

    for c in configs:
        if not isinstance(c.get("name"), str) or not isinstance(c.get("args"), list):
            raise SystemExit(f"sweep config {c!r}: expected {{\"name\": str, \"args\": [bas arguments], \"cpus\": n}}")
    started_here = _start(ray, address, workers)
    try:
        fn = ray.remote(one)
        refs = [fn.options(num_cpus=c.get("cpus", 1), max_retries=0).remote(c) for c in configs]
        return ray.get(refs)
    finally:
        if started_here:
            ray.shutdown()


def main(argv: Optional[Iterable[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bas_py.cluster", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    ev = sub.add_parser("eval", help="run a campaign planned by `bas eval --executor ray`")
    ev.add_argument("dir", type=Path)
    ev.add_argument("--shard-episodes", type=int, default=4)
    sw = sub.add_parser("sweep", help="run bas commands (training configurations) as Ray tasks")
    sw.add_argument("file", type=Path, help='JSON list of {"name", "args", "cpus"}')
    for p in (ev, sw):
        p.add_argument("--address", default=None, help="a running cluster (default: a local instance for the run)")
        p.add_argument("--workers", type=int, default=2, help="Ray worker processes (tasks at once)")
        p.add_argument("--bas", default=None, help="the bas executable on the workers")
    a = ap.parse_args(list(argv) if argv is not None else None)
    if a.workers < 1:
        ap.error(f"--workers {a.workers}: expected at least 1")
    if a.command == "eval":
        if a.shard_episodes < 1:
            ap.error(f"--shard-episodes {a.shard_episodes}: expected at least 1")
        n = run_campaign(a.dir, a.address, a.workers, a.shard_episodes, a.bas)
        print(f"{n} episodes appended to {a.dir / 'episodes.jsonl'}")
        return 0
    results = run_sweep(json.loads(a.file.read_text()), a.address, a.workers, a.bas)
    for r in results:
        print(json.dumps(r))
    return 0 if all(r["returncode"] == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
