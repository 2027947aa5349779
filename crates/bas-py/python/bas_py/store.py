"""The campaign store `bas eval` writes and `bas report` reads (`bas_eval::campaign`), kept the
same from Python (`bas_py.libero` campaigns and the Ray driver `bas_py.cluster` append to it): ``plan.json`` (tasks, conditions, arms, seeds, episodes, settings, file
digests) and ``episodes.jsonl``, one finished episode per line, flushed before it counts. A
killed campaign resumes where it stopped: an episode counts once, by its key; only a torn last
line (a line being written when the campaign was killed) is cut off and run again, its bytes first
copied to ``episodes.jsonl.torn-<unix time>``; any other line that is not a row, a row outside the
plan and a second row for a key are refused with their line number, the file left as it is; a
directory holding another plan, or whose files changed, is refused.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from typing import BinaryIO, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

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
        self.rows, self._file = open_rows(self.path, self.plan)
        self.done = {key_of(r) for r in self.rows}

    def append(self, row: dict) -> None:
        line = (json.dumps(row, separators=(",", ":")) + "\n").encode()
        self._file.write(line)
        self._file.flush()
        os.fsync(self._file.fileno())
        self.rows.append(row)
        self.done.add(key_of(row))

    def close(self) -> None:
        self._file.close()


def open_rows(path: str, plan: Mapping) -> Tuple[List[dict], BinaryIO]:
    """The rows of the episodes file at ``path`` (``parse_rows``'s rules; a torn last line cut
    after its bytes are copied aside) and the file, open to append after them."""
    data = b""
    if os.path.exists(path):
        with open(path, "rb") as f:
            data = f.read()
    rows, torn, unterminated = parse_rows(path, data, plan)
    if torn is not None:
        line, start, reason = torn
        copy = _keep_copy(path, data[start:])
        with open(path, "r+b") as f:
            f.truncate(start)
            f.flush()
            os.fsync(f.fileno())
        sys.stderr.write(f"{path} line {line}: torn last line ({reason}) cut; its {len(data) - start} bytes are kept in {copy}\n")
    out = open(path, "ab")
    if unterminated:  # a whole row whose newline was never written: kept, its line ended
        out.write(b"\n")
        out.flush()
    return rows, out


def key_of(row: Mapping) -> Key:
    return (row["task"], row["condition"], row["arm"], int(row["seed"]), int(row["episode"]))


def _row_key(raw: bytes) -> Optional[Tuple[dict, Key]]:
    """The row on one line and its key, or None when the line is not a row (not JSON, not an
    object, or without a key of the right types)."""
    try:
        row = json.loads(raw)
    except ValueError:
        return None
    if not isinstance(row, dict):
        return None
    t, c, a, s, e = (row.get(f) for f in ("task", "condition", "arm", "seed", "episode"))
    if not (isinstance(t, str) and isinstance(c, str) and isinstance(a, str)):
        return None
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (s, e)):
        return None
    return row, (t, c, a, s, e)


def in_plan(plan: Mapping, k: Key) -> bool:
    """Whether ``k`` is one of the plan's episodes (``keys(plan)`` yields it)."""
    t, c, a, s, e = k
    return t in plan["tasks"] and c in plan["conditions"] and any(x["name"] == a for x in plan["arms"]) and s in plan["seeds"] and e < plan["episodes"]


def _show(k: Key) -> str:
    return f"episode (task {k[0]}, condition {k[1]}, arm {k[2]}, seed {k[3]}, episode {k[4]})"


def parse_rows(path: str, data: bytes, plan: Mapping) -> Tuple[List[dict], Optional[Tuple[int, int, str]], bool]:
    """The rows in ``data`` (the contents of ``path``, named in errors), as `bas_eval::campaign`
    reads them: ``(rows, torn, unterminated)``, ``torn`` the (line number, byte offset, reason)
    of a torn last line, ``unterminated`` when the last row's newline was never written. Only the
    last line may be torn; any other line that is not a row, a row whose key is not in ``plan``
    and a second row for a key raise `StoreError` naming the line."""
    rows: List[dict] = []
    first: Dict[Key, int] = {}
    torn = None
    unterminated = False
    start, line = 0, 0
    while start < len(data):
        line += 1
        nl = data.find(b"\n", start)
        end, nxt = (len(data), len(data)) if nl < 0 else (nl, nl + 1)
        got = _row_key(data[start:end])
        if got is None:
            if nxt == len(data):
                torn = (line, start, "no end of line and not a row" if nl < 0 else "not a row")
                break
            raise StoreError(f"{path} line {line}: not a row; only a torn last line is cut, so nothing was deleted: repair or remove that line")
        row, k = got
        if not in_plan(plan, k):
            raise StoreError(f"{path} line {line}: {_show(k)} is not an episode of this campaign's plan; nothing was deleted: remove that line or use the plan it belongs to")
        if k in first:
            raise StoreError(f"{path} line {line}: a second row for {_show(k)} (the first is on line {first[k]}); nothing was deleted: keep one row per episode")
        first[k] = line
        rows.append(row)
        unterminated = nl < 0
        start = nxt
    return rows, torn, unterminated


def _keep_copy(path: str, data: bytes) -> str:
    """Writes ``data`` to a new file ``PATH.torn-<unix time>`` (a counter added when that exists),
    synced before it returns the name."""
    now = int(time.time())
    for n in range(1000):
        copy = f"{path}.torn-{now}" + (f".{n}" if n else "")
        try:
            fd = os.open(copy, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            continue
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        return copy
    raise StoreError(f"no free name {path}.torn-{now}.N for the torn line's copy")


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
