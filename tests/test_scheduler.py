"""pipeline.scheduler (``lada repro``'s engine) on a toy git+DVC project with the real DVC: stages
overlap, the lock it writes is the one ``dvc repro`` writes, a failure stops only what depends on
it, and a rerun resumes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from toy_repo import git_dvc_init

from pipeline import scheduler
from pipeline.dvcfile import load_stages

BIN = Path(sys.executable).parent
# out path, content; the start/end times go to a log outside the project (the outs stay deterministic)
STEP = ("import pathlib,sys,time,os; log=pathlib.Path(os.environ['TOY_LOG']); t0=time.time(); "
        "time.sleep(float(sys.argv[3])); fail=pathlib.Path(os.environ['TOY_LOG']).with_name('fail-'+sys.argv[2]); "
        "sys.exit(7) if fail.exists() else None; p=pathlib.Path(sys.argv[1]); "
        "p.parent.mkdir(parents=True,exist_ok=True); p.write_text(sys.argv[2]); "
        "open(log,'a').write(f'{sys.argv[2]} {t0} {time.time()} {len(os.sched_getaffinity(0))}\\n')")


def _stage(out: str, tag: str, sleep: float, deps: list[str]) -> dict:
    return {"cmd": f'python -c "{STEP}" {out} {tag} {sleep}', "deps": deps, "outs": [out]}


def _toy(root: Path) -> None:
    root.mkdir(parents=True)
    (root / "params.yaml").write_text(yaml.safe_dump({"n": 1}))
    stages = {
        "prepare": _stage("data/p.txt", "prepare", 0, []),
        "left": _stage("data/l.txt", "left", 4, ["data/p.txt"]),
        "right": _stage("data/r.txt", "right", 4, ["data/p.txt"]),
        "join": _stage("data/j.txt", "join", 0, ["data/l.txt", "data/r.txt"]),
        "side": _stage("data/s.txt", "side", 0, []),
    }
    (root / "dvc.yaml").write_text(yaml.safe_dump({"stages": stages}, sort_keys=False, width=1000))
    git_dvc_init(root)


def _log(path: Path) -> dict[str, list[tuple[float, float]]]:
    runs: dict[str, list[tuple[float, float]]] = {}
    for line in path.read_text().splitlines() if path.exists() else []:
        tag, t0, t1, _cores = line.split()
        runs.setdefault(tag, []).append((float(t0), float(t1)))
    return runs


def _status(root: Path) -> dict:
    r = subprocess.run([str(BIN / "dvc"), "status", "--json"], cwd=root, capture_output=True, text=True, check=True)
    return json.loads(r.stdout or "{}")


def _lock_hashes(root: Path) -> dict:
    lock = yaml.safe_load((root / "dvc.lock").read_text())["stages"]
    return {name: {"cmd": s["cmd"], "deps": sorted((d["path"], d["md5"]) for d in s.get("deps", [])),
                   "outs": sorted((o["path"], o["md5"]) for o in s.get("outs", []))} for name, s in lock.items()}


@pytest.fixture
def toy(tmp_path, monkeypatch):
    root = tmp_path / "proj"
    _toy(root)
    monkeypatch.setenv("TOY_LOG", str(tmp_path / "log" / "runs.txt"))
    (tmp_path / "log").mkdir()
    return root


def test_stages_run_side_by_side_and_the_lock_is_dvc_repros(toy, tmp_path):
    stages, todo = scheduler.plan(toy)
    assert todo.index("prepare") < todo.index("left") < todo.index("join")
    lines: list[str] = []
    out = scheduler.run(toy, stages, todo, jobs=2, echo=lines.append)
    assert sorted(out.ran) == sorted(stages) and not out.failed and not out.not_started
    runs = _log(tmp_path / "log" / "runs.txt")
    (l0, l1), (r0, r1) = runs["left"][0], runs["right"][0]
    assert max(l0, r0) < min(l1, r1), runs            # the two independent stages overlapped
    assert runs["join"][0][0] >= max(l1, r1)          # and join waited for both
    assert _status(toy) == {}
    assert any(line.startswith("[left] ") or line.startswith("Running stage 'left'") for line in lines)
    # The same project reproduced by `dvc repro` itself, one stage at a time: the same lock entries.
    twin = tmp_path / "twin"
    _toy(twin)
    subprocess.run([str(BIN / "dvc"), "repro", "-q"], cwd=twin, check=True, capture_output=True)
    assert _lock_hashes(toy) == _lock_hashes(twin)
    # Nothing is left to do, and a forced plan is every stage.
    assert scheduler.plan(toy)[1] == []
    assert sorted(scheduler.plan(toy, force=True)[1]) == sorted(stages)
    assert scheduler.plan(toy, targets=["join"], force=True)[1] == [n for n in todo if n != "side"]


def test_a_failure_stops_only_its_downstream_and_a_rerun_resumes(toy, tmp_path, monkeypatch):
    monkeypatch.setenv("LADA_TRACKING", "0")          # the parent run is tested with `lada repro` below
    log, fail = tmp_path / "log" / "runs.txt", tmp_path / "log" / "fail-right"
    fail.write_text("x")
    stages, todo = scheduler.plan(toy)
    out = scheduler.run(toy, stages, todo, jobs=2, echo=lambda line: None)
    assert list(out.failed) == ["right"] and "exited 7" in out.failed["right"]
    assert out.not_started == ["join"]
    assert {"prepare", "left"} <= set(out.ran)        # what finished is committed
    status = _status(toy)
    assert "prepare" not in status and "left" not in status and {"right", "join"} <= set(status)
    assert not (toy / "data/j.txt").exists()
    with pytest.raises(RuntimeError, match=r"stages failed: \['right'\]"):
        scheduler.repro(toy, jobs=2, echo=lambda line: None)
    fail.unlink()
    before = _log(log)
    done = scheduler.repro(toy, jobs=2, echo=lambda line: None)
    assert sorted(done.ran) == ["join", "right"]
    after = _log(log)
    assert after["left"] == before["left"] and len(after["prepare"]) == 1 and len(after["right"]) == 1
    assert _status(toy) == {}


def test_unknown_targets_and_bad_jobs_are_refused(toy):
    with pytest.raises(KeyError, match="nope"):
        scheduler.plan(toy, targets=["nope"])
    stages = load_stages(toy / "dvc.yaml")
    with pytest.raises(ValueError, match="jobs"):
        scheduler.run(toy, stages, list(stages), jobs=0)


def test_slots_split_the_cores_and_a_stage_runs_on_its_own(toy, tmp_path):
    assert scheduler.slots(2, [0, 1]) == [{0}, {1}]
    assert scheduler.slots(2, [0, 1, 2, 3, 4]) == [{0, 1}, {2, 3}]
    assert scheduler.slots(3, [0, 1]) == [None, None, None]
    cores = sorted(os.sched_getaffinity(0))
    stages, todo = scheduler.plan(toy)
    scheduler.run(toy, stages, todo, jobs=len(cores), echo=lambda line: None)
    seen = {line.split()[0]: int(line.split()[3]) for line in (tmp_path / "log" / "runs.txt").read_text().splitlines()}
    assert set(seen.values()) == {1}, seen              # one core a stage
    assert sorted(os.sched_getaffinity(0)) == cores    # the caller's own affinity is untouched
    scheduler.run(toy, stages, ["side"], jobs=1, echo=lambda line: None)
    assert int((tmp_path / "log" / "runs.txt").read_text().splitlines()[-1].split()[3]) == len(cores)


def test_priority_is_the_longest_chain_of_expected_seconds(toy):
    stages = load_stages(toy / "dvc.yaml")
    names = list(stages)
    cost = scheduler.expected_seconds(names, {"prepare": 1, "left": 10, "right": 2, "join": 1, "side": 5})
    assert scheduler.critical_path(stages, names, cost) == {"prepare": 12, "left": 11, "right": 3, "join": 1, "side": 5}
    # no record of a stage: its group's median, else the longest record, else 1 (then it counts stages)
    assert scheduler.expected_seconds(["finetune@c", "eval@x"], {"finetune@a": 10, "finetune@b": 30, "demos@a": 1}) \
        == {"finetune@c": 20, "eval@x": 30}
    assert scheduler.critical_path(stages, names, scheduler.expected_seconds(names, {})) == \
        {"prepare": 3, "left": 2, "right": 2, "join": 1, "side": 1}


def test_a_run_records_its_stage_times_and_the_next_follows_them(toy, tmp_path):
    times = toy / scheduler.TIMES_FILE
    # side heads the longest expected chain (100 s against prepare -> left -> join, 3 s)
    scheduler.save_times(times, {"side": 100.0, "prepare": 1, "left": 1, "right": 1, "join": 1, "gone": 3.0})
    stages, todo = scheduler.plan(toy)
    out = scheduler.run(toy, stages, todo, jobs=1, echo=lambda line: None, times=times)
    assert sorted(out.ran) == sorted(stages)
    runs = _log(tmp_path / "log" / "runs.txt")
    assert min(runs, key=lambda tag: runs[tag][0][0]) == "side"
    recorded = scheduler.load_times(times)
    assert set(recorded) == set(stages) | {"gone"}               # merged: old records are kept
    assert recorded["left"] >= 4 and recorded["side"] < 100
    times.write_text("[1, 2]")
    with pytest.raises(ValueError, match="stage_times.json"):
        scheduler.load_times(times)


def test_the_next_stage_starts_while_the_last_one_commits(toy, tmp_path, monkeypatch):
    """A stage's cores are free once its commands end: its ``dvc commit`` runs beside the next stage."""
    import time as _time
    real = scheduler.run_dvc
    commits: list[tuple[str, float, float]] = []

    def slow_commit(root, *args):
        t0 = _time.time()
        if args[-1] == "prepare":
            _time.sleep(3)
        real(root, *args)
        commits.append((args[-1], t0, _time.time()))

    monkeypatch.setattr(scheduler, "run_dvc", slow_commit)
    stages, todo = scheduler.plan(toy)
    scheduler.run(toy, stages, todo, jobs=1, echo=lambda line: None)
    runs = _log(tmp_path / "log" / "runs.txt")
    (_, c0, c1), = [c for c in commits if c[0] == "prepare"]
    assert c0 < runs["side"][0][0] < c1, (commits, runs)         # side ran during prepare's commit
    assert runs["left"][0][0] > c1 and runs["right"][0][0] > c1  # prepare's children waited for it


def test_lada_repro_runs_the_scheduler_under_one_parent_run(toy, tmp_path, monkeypatch):
    monkeypatch.chdir(toy)
    monkeypatch.setenv("LADA_ROOT", str(toy))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    r = subprocess.run([str(BIN / "lada"), "repro", "--jobs", "2"], cwd=toy, capture_output=True, text=True,
                       env={**os.environ, "PATH": f"{BIN}:{os.environ['PATH']}"})
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "5 stage(s) to run, 2 at a time" in r.stdout
    assert _status(toy) == {}
    import sqlite3
    with sqlite3.connect(toy / "mlflow.db") as db:
        rows = db.execute("select r.name, r.status, t.value from runs r join tags t on t.run_uuid = r.run_uuid "
                          "where t.key = 'jobs'").fetchall()
    assert rows == [("repro", "FINISHED", "2")]
    shutil.rmtree(toy / "data")
    r = subprocess.run([str(BIN / "lada"), "repro", "--jobs", "-1"], cwd=toy, capture_output=True, text=True)
    assert r.returncode == 2 and "--jobs" in r.stderr
