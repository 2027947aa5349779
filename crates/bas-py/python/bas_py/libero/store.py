"""The campaign store `bas eval` writes and `bas report` reads (`bas_eval::campaign`), kept the
same from Python: ``plan.json`` (tasks, conditions, arms, seeds, episodes, settings, file
digests) and ``episodes.jsonl``, one finished episode per line, flushed before it counts. A
killed campaign resumes where it stopped: an episode counts once, by its key; a torn last line
is cut off and run again; a directory holding another plan, or whose files changed, is refused.
"""

from __future__ import annotations

import hashlib
import json
import os
from typing import Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

Key = Tuple[str, str, str, int, int]  # task, condition, arm, seed, episode


def digest_dir(path: str) -> str:
    """sha256 over the regular files directly in ``path`` (names and bytes, in name order), as
    `bas_eval::campaign::digest_dir` computes it."""
    h = hashlib.sha256()
    names = sorted(n for n in os.listdir(path) if os.path.isfile(os.path.join(path, n)))
    for n in names:
        data = open(os.path.join(path, n), "rb").read()
        nb = n.encode()
        h.update(len(nb).to_bytes(8, "little"))
        h.update(nb)
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


def scene_seed(seed: int, episode: int) -> int:
    """The plan's `wide` scene seeds: distinct for every seed and episode below 2^32."""
    return (seed << 32) | episode


class StoreError(RuntimeError):
    pass


class Store:
    def __init__(self, out: str, plan: Mapping):
        os.makedirs(out, exist_ok=True)
        self.dir = out
        plan_path = os.path.join(out, "plan.json")
        if os.path.exists(plan_path):
            old = json.load(open(plan_path))
            differ = [k for k in ("tasks", "conditions", "arms", "seeds", "episodes", "settings") if old.get(k) != plan.get(k)]
            if differ:
                raise StoreError(f"{out}: this directory holds a campaign of another plan ({', '.join(differ)} differ); use a new --out or the same plan")
            for f, was in old.get("files", {}).items():
                now = plan.get("files", {}).get(f)
                if now is not None and now != was:
                    raise StoreError(f"{out}: {f} changed since this campaign started (sha256 {was}, now {now}); restore it or use a new --out")
            self.plan = old
        else:
            with open(plan_path, "w") as f:
                json.dump(plan, f, indent=2)
            self.plan = dict(plan)
        self.path = os.path.join(out, "episodes.jsonl")
        self.rows: List[dict] = []
        seen = set()
        good = 0
        if os.path.exists(self.path):
            with open(self.path, "rb") as f:
                for raw in f:
                    if not raw.endswith(b"\n"):
                        break
                    try:
                        row = json.loads(raw)
                    except ValueError:
                        break
                    k = key_of(row)
                    if k not in seen:
                        seen.add(k)
                        self.rows.append(row)
                    good += len(raw)
        self._file = open(self.path, "ab")
        self._file.truncate(good)  # a torn tail: a line being written when the campaign was killed
        self.done = seen

    def append(self, row: dict) -> None:
        line = (json.dumps(row, separators=(",", ":")) + "\n").encode()
        self._file.write(line)
        self._file.flush()
        os.fsync(self._file.fileno())
        self.rows.append(row)
        self.done.add(key_of(row))

    def close(self) -> None:
        self._file.close()


def key_of(row: Mapping) -> Key:
    return (row["task"], row["condition"], row["arm"], int(row["seed"]), int(row["episode"]))


def keys(plan: Mapping) -> Iterator[Key]:
    """In the order `bas eval` runs them: episode, seed, task, condition, arm (every arm of a
    scene one after the other, so a partial campaign stays paired)."""
    for e in range(plan["episodes"]):
        for s in plan["seeds"]:
            for t in plan["tasks"]:
                for c in plan["conditions"]:
                    for a in plan["arms"]:
                        yield (t, c, a["name"], s, e)


def arm(spec: str, checkpoint: Optional[str], modes: Sequence[str]) -> Dict:
    """``MODE`` or ``NAME=MODE@CHECKPOINT``, as `bas eval --arms` reads them."""
    name, _, rest = spec.partition("=")
    rest = rest or name
    mode, _, ck = rest.partition("@")
    if mode not in modes:
        raise StoreError(f"arm {spec!r}: unknown mode {mode!r}, expected one of {', '.join(modes)}")
    out = {"name": name, "mode": mode}
    if mode != "frozen":
        ck = ck or checkpoint
        if not ck:
            raise StoreError(f"arm {spec!r}: mode {mode} needs a checkpoint (--checkpoint or NAME=MODE@DIR)")
        out["checkpoint"] = ck
    return out
