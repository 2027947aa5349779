"""Campaigns on a local Ray instance (`bas eval --executor ray`, driver `bas_py.cluster`): the
same episodes, key for key, as the local executor with the same seeds; a Ray worker killed
mid-campaign, and every episode is still in the store exactly once."""

import json
import os
import signal
import subprocess
import time
from pathlib import Path

from conftest import BAS, ROOT

CAMPAIGN = ["--task", "object_milk", "--conditions", "clean", "--arms", "frozen,core", "--seeds", "7"]
ENV = {**os.environ, "XDG_RUNTIME_DIR": os.environ.get("XDG_RUNTIME_DIR", "/tmp")}


def bas_eval(out: Path, *extra: str, **popen):
    cmd = [str(BAS), "eval", *CAMPAIGN, "--out", str(out), *extra]
    if popen:
        return subprocess.Popen(cmd, cwd=ROOT, env=ENV, text=True, **popen)
    return subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=600)


def rows(campaign: Path):
    out = []
    for line in (campaign / "episodes.jsonl").read_text().splitlines():
        r = json.loads(line)
        r.pop("latency_us", None)  # wall-clock round trips differ run to run
        out.append(r)
    return out


def key(r):
    return (r["task"], r["condition"], r["arm"], r["seed"], r["episode"])


def test_a_ray_campaign_has_the_local_executors_episodes_key_for_key(tmp_path):
    local = bas_eval(tmp_path / "local", "--episodes", "2")
    assert local.returncode == 0, local.stderr
    ray = bas_eval(tmp_path / "ray", "--episodes", "2", "--executor", "ray", "--workers", "2", "--shard-episodes", "1")
    assert ray.returncode == 0, ray.stderr[-3000:]
    assert "4 of 4 episodes" in ray.stdout
    a = {key(r): r for r in rows(tmp_path / "local")}
    b = {key(r): r for r in rows(tmp_path / "ray")}
    assert len(a) == 4 and a.keys() == b.keys()
    for k in a:
        assert a[k] == b[k], k
    # The driver's files: the options, every key, the paths that travel.
    keys = json.loads((tmp_path / "ray" / "ray" / "keys.json").read_text())
    assert sorted(map(key, keys)) == sorted(a)


def _shard_processes():
    """(pid, parent pid) of every running `bas eval-shard`."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
            if len(cmd) > 1 and cmd[1] == b"eval-shard":
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
                found.append((int(d.name), ppid))
        except (OSError, IndexError, ValueError):
            continue
    return found


def test_a_killed_ray_worker_loses_no_episode_and_counts_none_twice(tmp_path):
    out = tmp_path / "killed"
    p = bas_eval(out, "--episodes", "6", "--executor", "ray", "--workers", "1", "--shard-episodes", "2", stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    killed = None
    deadline = time.time() + 300
    try:
        while time.time() < deadline and p.poll() is None:
            store = out / "episodes.jsonl"
            done = len(store.read_text().splitlines()) if store.exists() else 0
            shards = _shard_processes()
            # Mid-campaign: a first task has come back and another is running.
            if done >= 2 and shards:
                _, worker = shards[0]
                os.kill(worker, signal.SIGKILL)  # the Ray worker process running the task
                killed = (worker, done)
                break
            time.sleep(0.2)
        stdout, stderr = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
    assert killed is not None, "no shard was running mid-campaign"
    assert p.returncode == 0, stderr[-3000:]
    assert "12 of 12 episodes" in stdout
    keys = [key(r) for r in rows(out)]
    assert len(keys) == 12 and len(set(keys)) == 12, f"lost or repeated episodes: {sorted(keys)}"
    assert killed[1] < 12


def test_a_training_sweep_runs_each_configuration_as_a_ray_task(tmp_path):
    records = tmp_path / "records.json"
    sweep = [
        {"name": "synth", "args": ["records", "synth", "--states", "40", "--out", str(records)]},
    ]
    # The sweep's tasks run in the driver's working directory; the second depends on the first's file,
    # so they run as two sweeps.
    for configs in (sweep, [
        {"name": f"train-{e}", "args": ["train", "--records", str(records), "--epochs", str(e), "--out", str(tmp_path / f"ckpt-{e}")]}
        for e in (2, 3)
    ] + [{"name": "bad", "args": ["train", "--records", str(tmp_path / "missing.json"), "--out", str(tmp_path / "x")]}]):
        f = tmp_path / "sweep.json"
        f.write_text(json.dumps(configs))
        p = subprocess.run(
            ["python3", "-m", "bas_py.cluster", "sweep", str(f), "--workers", "2", "--bas", str(BAS)],
            cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300,
        )
        results = {r["name"]: r for r in map(json.loads, p.stdout.splitlines())}
        assert set(results) == {c["name"] for c in configs}, p.stdout + p.stderr[-2000:]
    assert results["train-2"]["returncode"] == 0 and results["train-3"]["returncode"] == 0
    for e in (2, 3):
        history = json.loads((tmp_path / f"ckpt-{e}" / "history.json").read_text())
        assert len(history) == e, history
    # A failing configuration is reported with its message, and fails the sweep.
    assert results["bad"]["returncode"] != 0 and any("missing.json" in line for line in results["bad"]["tail"])
    assert p.returncode == 1
