"""bas_py.libero against real LIBERO (MuJoCo, EGL), run in the LIBERO venv scripts/test.sh makes.

The policy here is the STAND-IN (bas_py.libero.standin: scripted from privileged object
positions, does the scene's original task whatever the prompt says), served by openpi's own
server code: a pipeline check, never a result. Small images (64 px, one camera), one task,
a handful of episodes.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[3]
BAS = Path(os.environ.get("BAS_BIN", ROOT / "target" / "release" / "bas"))
SUITE, TASK = "libero_object", 0
SMALL = ["--cameras", "observation/image", "--render-size", "64", "--image-size", "64"]
ENV = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl", "XDG_RUNTIME_DIR": os.environ.get("XDG_RUNTIME_DIR", "/tmp")}

from bas_py.libero import campaign, cases, env as lenv, policy as lpolicy, preserve, standin  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def libero(*args, check=True, timeout=900):
    p = subprocess.run([sys.executable, "-m", "bas_py.libero", *args], env=ENV, capture_output=True, text=True, timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"python -m bas_py.libero {' '.join(args)} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
    return p


@pytest.fixture
def standin_server():
    """The stand-in behind openpi-server's WebsocketPolicyServer, in its own process."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "bas_py.libero", "standin", "--suite", SUITE, "--task", str(TASK), "--port", str(port)], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lpolicy.WebsocketPolicy(f"ws://127.0.0.1:{port}", connect_timeout=120)  # waits on /healthz
    yield proc, f"ws://127.0.0.1:{port}"
    if proc.poll() is None:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.fixture
def serve_for():
    procs = []

    def start(checkpoint, service):
        p = subprocess.Popen([str(BAS), "serve", "--service", service, "--checkpoint", str(checkpoint)], env=ENV, stderr=subprocess.PIPE, text=True)
        deadline = time.time() + 30
        while time.time() < deadline:
            if "serving" in p.stderr.readline():
                procs.append(p)
                return p
        p.kill()
        raise AssertionError("bas serve did not start")

    yield start
    for p in procs:
        p.terminate()
        p.wait(timeout=10)


def rows(out):
    return [json.loads(line) for line in open(Path(out) / "episodes.jsonl")]


# ---- cases from the task files -------------------------------------------------------------


def test_generated_cases_rewrite_three_blocks_and_libero_parses_their_goals(tmp_path):
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    original = open(cases.bddl_path(SUITE, TASK)).read()
    swaps = cases.cases(SUITE, TASK, "break:target_object")
    # libero_object task 0 (alphabet soup): the five other objects of its scene, one swap each.
    assert sorted(c.goal[0][1] for c in swaps) == ["butter_1", "cream_cheese_1", "milk_1", "salad_dressing_1", "tomato_sauce_1"]
    for c in swaps + cases.cases(SUITE, TASK, "control"):
        path = tmp_path / f"{c.variant}-{c.condition.replace(':', '_')}.bddl"
        path.write_text(c.bddl)
        parsed = robosuite_parse_problem(str(path))
        assert [tuple(p) for p in parsed["goal_state"]] == list(c.goal)
        assert " ".join(parsed["language_instruction"]) == c.language.lower()
        # Everything but the language, the objects of interest and the goal is byte-identical.
        for block in ("(:regions", "(:objects", "(:init", "(:fixtures"):
            s, e = cases.find_block(original, block)
            assert original[s:e] in c.bddl
    for c in swaps:
        noun = c.goal[0][1][:-2].replace("_", " ")
        assert noun in c.language and "alphabet soup" not in c.language
        assert c.original_goal == (("in", "alphabet_soup_1", "basket_1_contain_region"),)
    controls = cases.cases(SUITE, TASK, "control")
    assert all(c.goal == c.original_goal and "alphabet soup" in c.language and c.language != "pick up the alphabet soup and place it in the basket" for c in controls)


def test_conditions_a_scene_cannot_give_are_refused_by_name():
    with pytest.raises(cases.CaseError, match="gives no break:destination"):
        cases.cases(SUITE, TASK, "break:destination")
    with pytest.raises(cases.CaseError, match="unknown condition 'break:colour'"):
        cases.cases(SUITE, TASK, "break:colour")
    with pytest.raises(cases.CaseError, match="task 10 is not in libero_object, expected 0..9"):
        cases.cases(SUITE, 10, "clean")
    # A break can name its object (the paper's per-object swaps): one case, renumbered.
    milk = cases.cases(SUITE, TASK, "break:target_object=milk")
    assert [(c.variant, c.goal, c.condition) for c in milk] == [(0, (("in", "milk_1", "basket_1_contain_region"),), "break:target_object=milk")]
    with pytest.raises(cases.CaseError, match="no break:target_object names 'ketchup'; expected one of butter, cream_cheese, milk, salad_dressing, tomato_sauce"):
        cases.cases(SUITE, TASK, "break:target_object=ketchup")
    # libero_spatial: the other black bowl, named by where it stands (a spatial relation).
    rel = cases.cases("libero_spatial", 0, "break:spatial_relation")
    assert [c.goal for c in rel] == [(("on", "akita_black_bowl_2", "plate_1"),)]
    assert rel[0].language == "pick up the black bowl next to the ramekin and place it on the plate"


def test_every_task_of_the_five_suites_has_controls_and_a_two_step_task_keeps_its_second_step():
    for suite in ("libero_object", "libero_spatial", "libero_goal", "libero_10", "libero_90"):
        s = cases._suite(suite)
        for t in range(s.n_tasks):
            language = s.get_task(t).language
            assert len(set(cases.rewordings(language)) - {language}) >= 2, (suite, t)
    assert cases.rewordings("turn on the stove and put the moka pot on it") == ["switch on the stove and put the moka pot on it", "turn the stove on and put the moka pot on it"]
    # "pick up X and place it ..." is one step, not two.
    assert cases.rewordings("pick up the book and place it in the back compartment of the caddy")[0] == "grab the book and put it in the back compartment of the caddy"
    both = cases.cases("libero_10", 0, "control")
    assert [c.language for c in both][0] == "place the alphabet soup and the tomato sauce in the basket"
    assert all(c.goal == c.original_goal and len(c.goal) == 2 for c in both)


def test_cases_cli_lists_every_case_with_its_diff():
    out = libero("cases", "--suite", SUITE, "--task", "0", "--conditions", "break:target_object,break:pro_task").stdout
    assert sum(line.startswith(f"{SUITE}/0/break:target_object/") for line in out.splitlines()) == 5
    assert "+    (And (in milk_1 basket_1_contain_region))" in out
    # LIBERO-PRO's task perturbation of task 0, prompted with its own BDDL language.
    assert f"{SUITE}/0/break:pro_task/0" in out and "'pick the cream cheese and place it in the basket'" in out


# ---- episodes: outcomes by LIBERO's predicates ----------------------------------------------


def test_the_stand_in_does_the_original_task_so_a_swap_counts_old_not_new():
    clean = cases.cases(SUITE, TASK, "clean")[0]
    swap = cases.cases(SUITE, TASK, "break:target_object")[0]
    pol = standin.StandInPolicy(SUITE, TASK)
    e1 = lenv.LiberoEnv(clean, ["observation/image"], 64, 64)
    e2 = lenv.LiberoEnv(swap, ["observation/image"], 64, 64)
    try:
        a = campaign.run_episode(e1, clean, pol, None, "frozen", 7, 0, 5, 280, privileged=True)
        b = campaign.run_episode(e2, swap, pol, None, "frozen", 7, 0, 5, 280, privileged=True)
    finally:
        e1.close()
        e2.close()
    assert a["outcome"] == "success" and not a["timed_out"]
    assert b["outcome"] == "old" and not b["timed_out"]
    # Same scene, same policy, same actions: the episode is the same up to its end.
    assert a["tcp_track"][0] == b["tcp_track"][0] and a["steps"] == b["steps"]


def test_a_malformed_answer_from_the_policy_is_refused_by_name():
    with pytest.raises(lpolicy.PolicyError, match=r"'actions' has shape \(10, 6\); expected \(H, 7\)"):
        lpolicy.check_actions({"actions": np.zeros((10, 6))}, "x")
    with pytest.raises(lpolicy.PolicyError, match="no 'actions'"):
        lpolicy.check_actions({"action": np.zeros((10, 7))}, "x")
    with pytest.raises(lpolicy.PolicyError, match="NaN"):
        lpolicy.check_actions({"actions": np.full((2, 7), np.nan)}, "x")
    with pytest.raises(lpolicy.PolicyError, match="expected ws://HOST:PORT"):
        lpolicy.WebsocketPolicy("http://localhost")
    with pytest.raises(lpolicy.PolicyError, match="no policy server answered"):
        lpolicy.WebsocketPolicy(f"ws://127.0.0.1:{free_port()}", connect_timeout=0.5)


def test_a_policy_that_does_not_answer_in_time_is_given_up_on_by_name():
    import threading

    from openpi_client.base_policy import BasePolicy
    from openpi_server import WebsocketPolicyServer

    class Slow(BasePolicy):
        def infer(self, obs):
            time.sleep(3.0)
            return {"actions": np.zeros((10, 7), np.float32)}

    port = free_port()
    threading.Thread(target=WebsocketPolicyServer(Slow(), host="127.0.0.1", port=port).serve_forever, daemon=True).start()
    pol = lpolicy.WebsocketPolicy(f"ws://127.0.0.1:{port}", connect_timeout=30, infer_timeout=0.5)
    t0 = time.time()
    with pytest.raises(lpolicy.PolicyError, match=r"^the policy server at ws://127.0.0.1:\d+ gave no answer within 0.5 s \(--infer-timeout\)$"):
        pol.infer({"prompt": "x"})
    assert time.time() - t0 < 2.0
    with pytest.raises(lpolicy.PolicyError, match="expected seconds > 0"):
        lpolicy.WebsocketPolicy(f"ws://127.0.0.1:{port}", infer_timeout=0)


# ---- the whole loop ---------------------------------------------------------------------------


def test_collect_train_evaluate_through_bas_serve_and_report(tmp_path, standin_server, serve_for):
    _, url = standin_server
    records = tmp_path / "records.json"
    libero("collect", "--suite", SUITE, "--task", "0", "--policy", url, "--rollouts", "2", "--stride", "2", "--privileged", *SMALL, "--out", str(records))
    recs = json.load(open(records))
    assert len(recs) >= 10 and {r["split"] for r in recs} == {"train", "val"}
    assert all(len(r["clean_base_action"]) == 70 and r["clean_instruction"] != r["break_instruction"] for r in recs)
    ckpt = tmp_path / "ckpt"
    t = subprocess.run([str(BAS), "train", "--records", str(records), "--out", str(ckpt), "--action-dim", "7", "--epochs", "5", "--quiet"], env=ENV, capture_output=True, text=True, timeout=600)
    assert t.returncode == 0, t.stderr
    service = f"pytest/libero/{os.getpid()}"
    serve_for(ckpt, service)
    out = tmp_path / "campaign"
    libero("eval", "--suite", SUITE, "--task", "0", "--policy", url, "--service", service, "--checkpoint", str(ckpt), "--arms", "frozen,core,full", "--conditions", "clean,break:target_object", "--episodes", "2", "--privileged", *SMALL, "--out", str(out))
    rs = rows(out)
    assert len(rs) == 12
    # Paired: every arm met the same init state and scene seed, and started from the same pose.
    by = {}
    for r in rs:
        by.setdefault((r["condition"], r["seed"], r["episode"]), []).append(r)
    for group in by.values():
        assert len(group) == 3 and len({(r["init_state"], r["episode_seed"], json.dumps(r["tcp_track"][0])) for r in group}) == 1
    frozen_swaps = [r for r in rs if r["arm"] == "frozen" and r["condition"] == "break:target_object"]
    assert all(r["outcome"] in ("old", "other_or_timeout") for r in frozen_swaps)
    assert all(len(r["latency_us"]) == r["chunks"] for r in rs)
    # full through the service: the probe view came from `bas serve`, the stand-in (blind to
    # images) answered it with the same chunk, so the views differ and the actions do not.
    full = [r for r in rs if r["arm"] == "full"]
    assert all(len(r["gaps"]) == len(r["probe_ms"]) == r["chunks"] for r in full)
    assert all(g[0] > 0 and g[2] == 0 for r in full for g in r["gaps"])
    assert json.load(open(out / "plan.json"))["settings"]["libero"]["preserve"] == {"mask": "ground-truth", "visual_features": "pixels", "probe_view": "canonical"}
    rep = subprocess.run([str(BAS), "report", "--campaign", str(out)], env=ENV, capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr
    assert "| libero_object/0 | core | break:target_object |" in rep.stdout and "12 of 12 episodes" in rep.stdout
    assert "| libero_object/0 | full | clean |" in rep.stdout


def test_resume_after_a_kill_and_a_dead_server_lose_no_finished_episode(tmp_path, standin_server):
    proc, url = standin_server
    out = tmp_path / "c"
    args = ["eval", "--suite", SUITE, "--task", "0", "--policy", url, "--arms", "frozen", "--conditions", "clean", "--episodes", "4", "--privileged", *SMALL, "--out", str(out)]
    libero(*args, "--limit", "1")
    assert len(rows(out)) == 1
    # A torn last line (killed mid-write) is cut off and that episode runs again.
    with open(out / "episodes.jsonl", "a") as f:
        f.write('{"task": "libero_object/0", "cond')
    libero(*args, "--limit", "1")
    assert [r["episode"] for r in rows(out)] == [0, 1]
    # The server dies in the middle of the campaign: it stops with an error naming the server;
    # every episode finished before stays, none is half-written.
    run = subprocess.Popen([sys.executable, "-m", "bas_py.libero", *args], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while len(rows(out)) < 3 and time.time() < deadline and run.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    _, err = run.communicate(timeout=120)
    assert run.returncode == 2 and f"the policy server at {url} went away" in err, err
    assert [r["episode"] for r in rows(out)] == [0, 1, 2]
    # Another plan in the same directory is refused by what differs.
    p = libero(*[a if a != "4" else "5" for a in args], "--connect-timeout", "1", check=False)
    assert p.returncode == 2 and "episodes differ" in p.stderr, p.stderr


def test_workers_and_ray_run_the_same_episodes_as_one_process(tmp_path, standin_server, tiny_checkpoint):
    _, url = standin_server
    common = ["eval", "--suite", SUITE, "--task", "0", "--policy", url, "--arms", "frozen,core", "--checkpoint", str(tiny_checkpoint), "--conditions", "clean,break:target_object", "--episodes", "2", "--privileged", *SMALL]
    libero(*common, "--out", str(tmp_path / "one"))
    libero(*common, "--workers", "2", "--out", str(tmp_path / "two"))
    # On Ray the core's checkpoint travels through the object store to the workers.
    libero(*common, "--executor", "ray", "--workers", "2", "--out", str(tmp_path / "ray"))
    same = lambda r: (r["task"], r["condition"], r["arm"], r["seed"], r["episode"], r["outcome"], r["steps"], r["init_state"], r["case"], json.dumps(r["tcp_track"]))  # noqa: E731
    one, two, ray = (sorted(map(same, rows(tmp_path / d))) for d in ("one", "two", "ray"))
    assert len(one) == 8 and one == two == ray
    # The core's chunks agree to float32 rounding (the matmul's summation order is not fixed across processes).
    chunks = [{same(r)[:5]: np.array(r["first_chunk"]) for r in rows(tmp_path / d)} for d in ("one", "two", "ray")]
    assert all(np.allclose(c[k], chunks[0][k], atol=1e-5) for c in chunks[1:] for k in chunks[0])
    assert json.load(open(tmp_path / "two" / "meta.json"))["workers"] == 2
    assert json.load(open(tmp_path / "ray" / "meta.json"))["executor"] == "ray"
    p = libero(*common, "--executor", "ray", "--service", "bas/x", "--out", str(tmp_path / "refused"), check=False)
    assert p.returncode == 2 and "--executor ray calibrates in process on every worker" in p.stderr, p.stderr


def test_a_ray_campaign_whose_policy_goes_away_stops_by_name_and_loses_nothing(tmp_path, standin_server):
    proc, url = standin_server
    out = tmp_path / "r"
    args = ["eval", "--suite", SUITE, "--task", "0", "--policy", url, "--arms", "frozen", "--conditions", "clean", "--episodes", "8", "--executor", "ray", "--workers", "2", "--privileged", *SMALL, "--out", str(out)]
    run = subprocess.Popen([sys.executable, "-m", "bas_py.libero", *args], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while (not (out / "episodes.jsonl").exists() or len(rows(out)) < 1) and time.time() < deadline and run.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    _, err = run.communicate(timeout=300)
    assert run.returncode == 2 and f"the policy server at {url} went away" in err, err
    done = rows(out)
    assert 1 <= len(done) < 8 and len({r["episode"] for r in done}) == len(done)


def test_appearance_shifts_change_the_image_not_the_scene_and_are_drawn_per_episode():
    def looks(condition, seeds):
        case = cases.cases(SUITE, TASK, condition)[0]
        e = lenv.LiberoEnv(case, ["observation/image"], 64, 64)
        try:
            out = []
            for seed in seeds:  # one environment, soft-reset: each episode's shift replaces the last
                e.reset(seed, 0)
                o = e.observation(case.language)
                out.append((o["observation/image"].astype(float), o["observation/state"]))
            return out, case
        finally:
            e.close()

    [(clean, state)], _ = looks("clean", [7])
    for shift in cases.SHIFTS:
        [(a, sa), (b, _), (again, _)], case = looks(shift, [7, 8, 7])
        assert case.goal == case.original_goal and not case.is_break
        assert np.allclose(sa, state), shift  # the same scene and arm
        assert np.abs(a - clean).mean() > 2.0, shift  # another appearance
        assert np.array_equal(a, again) and not np.array_equal(a, b), shift  # drawn from the episode's seed


def test_a_worker_killed_mid_episode_stops_the_campaign_by_name_and_loses_nothing(tmp_path, standin_server):
    _, url = standin_server
    out = tmp_path / "w"
    args = ["eval", "--suite", SUITE, "--task", "0", "--policy", url, "--arms", "frozen", "--conditions", "clean", "--episodes", "6", "--workers", "2", "--privileged", *SMALL, "--out", str(out)]
    run = subprocess.Popen([sys.executable, "-m", "bas_py.libero", *args], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while (not (out / "episodes.jsonl").exists() or len(rows(out)) < 1) and time.time() < deadline and run.poll() is None:
        time.sleep(0.2)
    children = subprocess.run(["pgrep", "-P", str(run.pid)], capture_output=True, text=True).stdout.split()
    workers = [int(p) for p in children if "spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes().decode(errors="replace")]
    assert len(workers) == 2, children
    os.kill(workers[0], signal.SIGKILL)
    _, err = run.communicate(timeout=300)
    assert run.returncode == 2 and "exited with code -9 in the middle of its episode" in err, err
    done = rows(out)
    assert 1 <= len(done) < 6 and len({r["episode"] for r in done}) == len(done)
    # The campaign resumes where it stopped and ends with every episode once.
    libero(*args)
    assert sorted(r["episode"] for r in rows(out)) == [0, 1, 2, 3, 4, 5]


# ---- the preserving modes: probe view, second query, features, fusion --------------------------


class SeeingPolicy:
    """TEST DOUBLE: the stand-in's chunk moved along x by the third-person image's brightness, so
    the probe view changes the action; records every observation and answer. ``features``: the
    answer also carries its own visual features (bas/visual_mid, bas/visual_late)."""

    def __init__(self, features=False):
        self.inner, self.features, self.seen = standin.StandInPolicy(SUITE, TASK), features, []

    def infer(self, obs):
        out = self.inner.infer(obs)
        img = obs["observation/image"].astype(np.float32) / 255
        out["actions"][:, 0] += 0.5 * (img.mean() - 0.5)
        if self.features:
            out[preserve.MID_KEY] = img.mean(axis=(0, 1))
            out[preserve.LATE_KEY] = img.std(axis=(0, 1))
        self.seen.append((obs, {k: np.array(v) for k, v in out.items()}))
        return out


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """A core trained in seconds on synthetic records: pres/full need a calibrator, not a good one."""
    import bas_py

    d = tmp_path_factory.mktemp("tiny")
    rng = np.random.default_rng(0)
    recs = []
    for i in range(20):
        a = rng.normal(0, 0.3, 70).astype(np.float32)
        recs.append(bas_py.triplet_record(clean_instruction="pick up the alphabet soup and place it in the basket", control_instruction="put the alphabet soup in the basket", break_instruction="pick up the milk and place it in the basket", clean_base_action=a, control_base_action=a, break_base_action=a + 0.1, expert_action=a, case_id=f"c{i % 4}", family="target", split="train" if i < 15 else "val", source_state_id=f"s{i}"))
    bas_py.save_records(recs, str(d / "records.json"))
    t = subprocess.run([str(BAS), "train", "--records", str(d / "records.json"), "--out", str(d / "ckpt"), "--action-dim", "7", "--epochs", "2", "--quiet"], env=ENV, capture_output=True, text=True, timeout=300)
    assert t.returncode == 0, t.stderr
    return d / "ckpt"


def test_pres_asks_the_policy_again_on_the_probe_of_the_third_person_view_and_executes_the_blend(tiny_checkpoint):
    import bas_py

    case = cases.cases(SUITE, TASK, "clean")[0]
    e = lenv.LiberoEnv(case, ["observation/image", "observation/wrist_image"], 64, 64)
    masks, instances = [], e.instances
    e.instances = lambda: masks.append(instances()) or masks[-1]
    pol = SeeingPolicy()
    # kappa_sem opened wide: the pixels' late gap would shut the gate (its factor is the test's subject elsewhere).
    cal = bas_py.Calibrator.load(str(tiny_checkpoint), gate={"kappa_sem": 1e6})
    try:
        row = campaign.run_episode(e, case, pol, cal, "pres", 7, 0, 5, 40, privileged=True, preserve=preserve.Preserve())
    finally:
        e.close()
    assert row["chunks"] == 8 and len(pol.seen) == 16 and len(masks) == 8
    assert len(row["gaps"]) == len(row["probe_ms"]) == len(row["tau"]) == 8
    for q in range(8):
        (o, _), (p, _) = pol.seen[2 * q], pol.seen[2 * q + 1]
        # Only the third-person view is probed: wrist, state and prompt are the original's.
        assert np.array_equal(o["observation/wrist_image"], p["observation/wrist_image"])
        assert np.array_equal(o["observation/state"], p["observation/state"]) and o["prompt"] == p["prompt"]
        inst, task, target = masks[q]
        keep = np.isin(inst, task)
        changed = (o["observation/image"] != p["observation/image"]).any(-1)
        assert keep.sum() > 100 and not changed[keep].any()  # the robot, the soup and the basket kept exactly
        assert changed[~keep].mean() > 0.5  # the rest canonicalised
        # The gate's evidence is the features of the two views and the two chunks (Eq. 7).
        mid, late = preserve.pixel_features(o["observation/image"])
        pmid, plate = preserve.pixel_features(p["observation/image"])
        g = row["gaps"][q]
        assert np.isclose(g[0], np.linalg.norm(mid - pmid), rtol=1e-4) and np.isclose(g[1], np.linalg.norm(late - plate), rtol=1e-4)
    # The first chunk executed is the gate's blend of the two answers (Eq. 8), with its tau.
    tau, a0, a_sty = row["tau"][0], pol.seen[0][1]["actions"], pol.seen[1][1]["actions"]
    assert tau > 0.05
    assert np.allclose(np.array(row["first_chunk"]).reshape(-1, 7), (1 - 0.25 * tau) * a0 + 0.25 * tau * a_sty, atol=1e-6)
    assert row["tau"][-1] == 0.0  # the phase factor: late in the episode the gate is shut


def test_the_gate_reads_the_policys_own_features_when_asked_and_names_them_when_missing(tiny_checkpoint):
    import bas_py

    case = cases.cases(SUITE, TASK, "clean")[0]
    cal = bas_py.Calibrator.load(str(tiny_checkpoint))
    e = lenv.LiberoEnv(case, ["observation/image"], 64, 64)
    try:
        pol = SeeingPolicy(features=True)
        row = campaign.run_episode(e, case, pol, cal, "full", 7, 0, 5, 10, privileged=True, preserve=preserve.Preserve(visual_features="policy"))
        (_, a), (_, b) = pol.seen[0], pol.seen[1]
        assert np.isclose(row["gaps"][0][0], np.linalg.norm(a[preserve.MID_KEY] - b[preserve.MID_KEY]), rtol=1e-4)
        assert np.isclose(row["gaps"][0][1], np.linalg.norm(a[preserve.LATE_KEY] - b[preserve.LATE_KEY]), rtol=1e-4)
        # A mask-free probe canonicalises the whole frame (and renders no segmentation).
        whole = SeeingPolicy()
        campaign.run_episode(e, case, whole, cal, "pres", 7, 0, 5, 5, privileged=True, preserve=preserve.Preserve(mask="none"))
        (o, _), (p, _) = whole.seen[0], whole.seen[1]
        assert (o["observation/image"] != p["observation/image"]).any(-1).mean() > 0.9
        with pytest.raises(lpolicy.PolicyError, match="has no 'bas/visual_mid'.*or use --visual-features pixels"):
            campaign.run_episode(e, case, SeeingPolicy(), cal, "pres", 7, 0, 5, 10, privileged=True, preserve=preserve.Preserve(visual_features="policy"))
    finally:
        e.close()


def test_probe_masks_degrade_the_ground_truth_as_bas_eval_does():
    rng = np.random.default_rng(1)
    inst = rng.integers(-1, 6, size=(64, 64))
    task, target = [0, 2, 3], 2
    truth = np.isin(inst, task)
    gt = preserve.keep_mask("ground-truth", inst, task, target, rng)
    assert gt.dtype == np.uint8 and np.array_equal(gt.astype(bool), truth)
    missed = preserve.keep_mask("missed-target", inst, task, target, rng).astype(bool)
    assert np.array_equal(missed, truth & (inst != target))
    half = preserve.keep_mask("iou:0.5", inst, task, target, rng).astype(bool)
    assert not (half & ~truth).any() and 0.45 < half.sum() / truth.sum() < 0.55  # a subset: IoU = |S| / |T|
    rand = preserve.keep_mask("random", inst, task, target, rng)
    assert rand.sum() == truth.sum() and not np.array_equal(rand.astype(bool), truth)
    assert preserve.keep_mask("none", inst, task, target, rng) is None
    for bad in ("iou:0", "iou:1.5", "iou:x", "truth"):
        with pytest.raises(ValueError, match="expected ground-truth, iou:X with 0 < X <= 1, missed-target, random or none"):
            preserve.parse_mask(bad)
