"""bas_py.store: the campaign store never drops a row. Only a torn last line is cut (its
bytes kept beside the file); a bad line elsewhere, a row outside the plan and a second row for a key
are refused by line number with the file untouched, as `bas report` (bas_eval::campaign) does.

store.py imports nothing from LIBERO: these run in any venv with bas_py installed.
"""

import glob
import json
import os
import random
import subprocess
from pathlib import Path

import pytest

from bas_py.store import Store, StoreError, in_plan, key_of, keys

ROOT = Path(__file__).resolve().parents[3]
BAS = Path(os.environ.get("BAS_BIN", ROOT / "target" / "release" / "bas"))

PLAN = {
    "tasks": ["libero_object/0"],
    "conditions": ["clean", "break"],
    "arms": [{"name": "frozen", "mode": "frozen"}],
    "seeds": [7, 11],
    "episodes": 3,
    "settings": {},
    "scene_seeds": "wide",
    "files": {},
}


def row(k):
    t, c, a, s, e = k
    return {"task": t, "condition": c, "arm": a, "seed": s, "episode": e, "outcome": "success", "episode_seed": (s << 32) | e, "steps": 10, "timed_out": False, "chunks": 1, "first_chunk": [0.0] * 7, "prefix": [0.0] * 7, "tau": [], "residual_norm": [], "latency_us": [], "tcp_track": []}


def line(k) -> bytes:
    return (json.dumps(row(k), separators=(",", ":")) + "\n").encode()


def store_with(tmp_path, n):
    """A campaign directory holding the plan's first ``n`` rows; its episodes.jsonl and bytes."""
    s = Store(str(tmp_path), PLAN)
    for k in list(keys(PLAN))[:n]:
        s.append(row(k))
    s.close()
    path = tmp_path / "episodes.jsonl"
    return path, path.read_bytes()


def copies(tmp_path):
    return sorted(glob.glob(str(tmp_path / "episodes.jsonl.torn-*")))


def lines(data: bytes):
    return data.splitlines(keepends=True)


def test_a_bad_line_in_the_middle_is_refused_by_its_number_and_nothing_is_deleted(tmp_path):
    path, data = store_with(tmp_path, 6)
    ls = lines(data)
    ls[2] = b'{"task":"libero_object/0","condi\n'
    bad = b"".join(ls)
    path.write_bytes(bad)
    with pytest.raises(StoreError, match=rf"{path} line 3: not a row.*nothing was deleted"):
        Store(str(tmp_path), PLAN)
    assert path.read_bytes() == bad, "the file is unchanged byte for byte"
    assert copies(tmp_path) == []


def test_a_torn_last_line_is_cut_its_bytes_kept_and_the_rows_before_kept(tmp_path, capsys):
    path, data = store_with(tmp_path, 5)
    for tail in (b'{"task":"libero_object/0","cond', b"garbage that ends its line\n"):
        path.write_bytes(data + tail)
        s = Store(str(tmp_path), PLAN)
        assert [key_of(r) for r in s.rows] == list(keys(PLAN))[:5]
        s.close()
        assert path.read_bytes() == data, "only the torn line was cut"
        (copy,) = copies(tmp_path)
        assert Path(copy).read_bytes() == tail, "the cut bytes are kept"
        assert "line 6: torn last line" in capsys.readouterr().err
        os.remove(copy)
    # A whole row whose newline was never written is a row: kept, its line ended.
    path.write_bytes(data[:-1])
    s = Store(str(tmp_path), PLAN)
    assert len(s.rows) == 5 and len(s.done) == 5
    s.append(row(list(keys(PLAN))[5]))
    s.close()
    assert path.read_bytes() == data + line(list(keys(PLAN))[5])
    assert copies(tmp_path) == []


def test_a_second_row_for_an_episode_is_refused_with_its_line(tmp_path):
    path, data = store_with(tmp_path, 4)
    ls = lines(data)
    ls.insert(3, ls[1])
    dup = b"".join(ls)
    path.write_bytes(dup)
    with pytest.raises(StoreError, match=r"line 4: a second row for episode \(task libero_object/0.*the first is on line 2"):
        Store(str(tmp_path), PLAN)
    assert path.read_bytes() == dup


@pytest.mark.parametrize("field,value", [("seed", 99), ("episode", 3), ("arm", "core"), ("task", "libero_object/1"), ("condition", "control")])
def test_a_row_outside_the_plan_is_refused_with_its_line(tmp_path, field, value):
    path, data = store_with(tmp_path, 3)
    r = row(list(keys(PLAN))[0])
    r[field] = value
    bad = data + (json.dumps(r) + "\n").encode() + line(list(keys(PLAN))[5])
    path.write_bytes(bad)
    with pytest.raises(StoreError, match=rf"line 4: episode .*{value}.* is not an episode of this campaign's plan"):
        Store(str(tmp_path), PLAN)
    assert path.read_bytes() == bad


def test_bas_report_refuses_the_same_rows_by_the_same_line(tmp_path):
    """The Rust reader (`bas report`) and this one agree on a duplicate and on a bad middle line."""
    path, data = store_with(tmp_path, 4)
    ls = lines(data)
    for bad, want in ((b"".join(ls[:3] + [ls[0]] + ls[3:]), "line 4: a second row"), (b"".join(ls[:1] + [b"{oops\n"] + ls[1:]), "line 2: not a row")):
        path.write_bytes(bad)
        with pytest.raises(StoreError, match=want):
            Store(str(tmp_path), PLAN)
        p = subprocess.run([str(BAS), "report", "--campaign", str(tmp_path)], capture_output=True, text=True)
        assert p.returncode != 0 and want in p.stderr, p.stderr
        assert path.read_bytes() == bad


def damage(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        kind = rng.randrange(5)
        at = rng.randint(0, len(b))
        junk = bytes(rng.choice(b'\n{}":,ax\xff0') for _ in range(rng.randint(0, 10)))
        if kind == 0 and b:
            b[min(at, len(b) - 1)] = rng.randrange(256)
        elif kind == 1:
            del b[at:]
        elif kind == 2:
            b[at:at] = junk
        elif kind == 3:
            b += junk
        else:
            ls = lines(bytes(b))
            if ls:
                ls.insert(rng.randint(0, len(ls)), rng.choice(ls))
                b = bytearray(b"".join(ls))
    return bytes(b)


def complete_rows(data: bytes):
    """Every newline-ended line of ``data`` that is a row of PLAN."""
    out = []
    for raw in lines(data):
        if not raw.endswith(b"\n"):
            continue
        try:
            r = json.loads(raw)
            k = key_of(r)
        except (ValueError, KeyError, TypeError):
            continue
        if isinstance(r, dict) and all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in k[3:]) and in_plan(PLAN, k):
            out.append(r)
    return out


def test_random_corruption_never_loses_a_valid_row(tmp_path):
    """400 random damages (overwritten bytes, cuts, inserted and appended bytes, repeated lines):
    either the store opens with every complete valid row kept and the file plus its torn copy are
    the damaged file, or it refuses naming a line and the file is untouched."""
    rng = random.Random(35)
    outcomes = {"opened": 0, "cut": 0, "refused": 0}
    for case in range(400):
        d = tmp_path / f"c{case}"
        path, data = store_with(d, rng.randint(0, 8))
        bad = damage(data, rng)
        path.write_bytes(bad)
        want = complete_rows(bad)
        try:
            s = Store(str(d), PLAN)
        except StoreError as e:
            assert f"{path} line " in str(e), (case, str(e))
            assert path.read_bytes() == bad, (case, "a refusal changed the file")
            assert copies(d) == []
            outcomes["refused"] += 1
            continue
        s.close()
        for r in want:
            assert r in s.rows, (case, "a complete row was lost", r)
        after, cs = path.read_bytes(), copies(d)
        assert len(cs) <= 1
        cut = Path(cs[0]).read_bytes() if cs else b""
        assert after + cut == bad or (not cut and after == bad + b"\n"), (case, "the file and its copy are not the damaged file")
        outcomes["cut" if cs else "opened"] += 1
        assert len(Store(str(d), PLAN).rows) == len(s.rows), "a second open finds the same rows"
    assert all(n > 20 for n in outcomes.values()), outcomes  # every branch was exercised


def test_the_ray_driver_opens_the_store_by_the_same_rules(tmp_path):
    from bas_py import cluster

    path, data = store_with(tmp_path, 4)
    ls = lines(data)
    # A bad middle line stops the driver by its number; before, it cut the file there.
    path.write_bytes(b"".join(ls[:1] + [b"not a row\n"] + ls[1:]))
    with pytest.raises(StoreError, match=rf"{path} line 2: not a row"):
        cluster.Store(tmp_path)
    assert len(lines(path.read_bytes())) == 5
    # A torn tail is cut, copied aside; the driver drops a row it already holds.
    path.write_bytes(data + b'{"task":"libero_o')
    s = cluster.Store(tmp_path)
    assert len(s.done) == 4 and path.read_bytes() == data and len(copies(tmp_path)) == 1
    ks = list(keys(PLAN))
    assert s.append(json.dumps(row(ks[4]))) and not s.append(json.dumps(row(ks[0])))
    assert [key_of(json.loads(line)) for line in lines(path.read_bytes())] == ks[:5]
