"""pipeline.tracking and pipeline.params: run naming, tags, parent link, metrics JSON == MLflow metrics,
and the fail-fast check of an unreachable store."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from pipeline import params as P
from pipeline import tracking as T

VENV_BIN = Path(sys.executable).parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc: subprocess.Popen, timeout: float = 15.0) -> None:
    """Stop a server we started (its own process group: uvicorn forks workers) by its pid."""
    if proc.poll() is not None:
        return
    pgid = os.getpgid(proc.pid)
    os.killpg(pgid, signal.SIGTERM)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        os.killpg(pgid, signal.SIGKILL)
        proc.wait(5)


def _post(url: str, body: dict) -> dict:
    req = urllib.request.Request(url, json.dumps(body).encode(), {"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def test_params_hash_is_order_independent_and_selects_keys(tmp_path, monkeypatch):
    a = {"x": {"b": 2, "a": 1}, "y": [1, 2], "z": "s"}
    b = {"z": "s", "y": [1, 2], "x": {"a": 1, "b": 2}}
    assert P.params_hash(a) == P.params_hash(b)
    assert P.params_hash(a, ["x.a"]) == P.params_hash({"x": {"a": 1}})
    assert P.params_hash(a, ["x.a"]) != P.params_hash(a, ["x.b"])
    with pytest.raises(KeyError, match="x.c"):
        P.params_hash(a, ["x.c"])
    (tmp_path / "params.yaml").write_text("seed: 1\nmodel: {dim: 8, depth: 2}\n")
    (tmp_path / "paper.yaml").write_text("model: {dim: 768}\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("LADA_ROOT", raising=False)
    monkeypatch.setenv("LADA_SEED", "5")
    p = P.load_params(overlay="paper.yaml")
    assert p == {"seed": 5, "model": {"dim": 768, "depth": 2}}


def test_git_dirty_ignores_what_a_running_repro_rewrites(tmp_path):
    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    git("config", "user.email", "t@example.com")
    git("config", "user.name", "t")
    for f in ("dvc.lock", "data/.gitignore", "reports/metrics/a.json", "lada/x.py", "params.yaml"):
        (tmp_path / f).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / f).write_text("0\n")
    git("add", "-A")
    git("commit", "-q", "-m", "init")
    assert P.git_info(tmp_path).dirty is False
    for f in ("dvc.lock", "data/.gitignore", "reports/metrics/a.json"):       # what dvc repro writes
        (tmp_path / f).write_text("1\n")
    (tmp_path / "untracked.txt").write_text("new\n")
    info = P.git_info(tmp_path)
    assert info.dirty is False and len(info.commit) == 40
    for f in ("lada/x.py", "params.yaml"):                                    # a source or a param
        (tmp_path / f).write_text("1\n")
        assert P.git_info(tmp_path).dirty is True
        git("checkout", "--", f)


def test_unreachable_http_store_fails_at_start_before_compute(monkeypatch):
    port = _free_port()            # nothing listens there
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"http://127.0.0.1:{port}")
    computed = []
    t0 = time.monotonic()
    with pytest.raises(T.TrackingStoreUnavailable, match=f"127.0.0.1:{port} is unreachable"):
        with T.stage_run("pretrain", "lada", {"a": 1}):
            computed.append(1)
    assert not computed
    assert time.monotonic() - t0 < 5


def test_unwritable_sqlite_store_fails_at_start(tmp_path, monkeypatch):
    # A regular file where the database's folder should be: unwritable even for root.
    (tmp_path / "blocker").write_text("")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/blocker/sub/mlflow.db")
    with pytest.raises(T.TrackingStoreUnavailable, match="cannot write"):
        with T.stage_run("eval_libero", "lada", {}):
            pytest.fail("the body ran")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"{tmp_path}/plain/path")
    with pytest.raises(T.TrackingStoreUnavailable, match="file store"):
        T.check_store()


def test_numeric_items_flattens_and_drops_non_metrics():
    got = T.numeric_items({"suite": {"libero_goal": {"success_rate": 0.5, "n": 10}}, "variant": "lada",
                           "ok": True, "task": {"put bowl (1)": 1}, "none": None, "ci95": [0.25, 0.75],
                           "suites": ["libero_goal"], "long": [1, 2, 3, 4, 5, 6, 7]})
    assert got == {"suite.libero_goal.success_rate": 0.5, "suite.libero_goal.n": 10.0, "ok": 1.0,
                   "task.put bowl _1_": 1.0, "ci95.0": 0.25, "ci95.1": 0.75}


@pytest.mark.slow
def test_two_stage_pipeline_against_a_real_mlflow_server(tmp_path, monkeypatch):
    port = _free_port()
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", "MLFLOW_DISABLE_TELEMETRY": "true"}
    log = open(tmp_path / "server.log", "w")
    server = subprocess.Popen(
        [str(VENV_BIN / "mlflow"), "server", "--backend-store-uri", f"sqlite:///{tmp_path}/mlflow.db",
         "--artifacts-destination", str(tmp_path / "art"), "--host", "127.0.0.1", "--port", str(port),
         "--workers", "1"],
        env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    uri = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                T.check_store(uri, timeout=1)
                break
            except T.TrackingStoreUnavailable:
                assert server.poll() is None, (tmp_path / "server.log").read_text()[-3000:]
                assert time.monotonic() < deadline, "mlflow server did not start in 90 s"
                time.sleep(0.5)
        monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
        monkeypatch.setenv("LADA_MLFLOW_EXPERIMENT", "pipeline-test")
        monkeypatch.delenv(T.PARENT_ENV, raising=False)
        monkeypatch.setenv("DVC_EXP_NAME", "exp-test")
        params = {"seed": 3, "pretrain": {"steps": 3, "lr": 0.001}, "eval": {"trials": 2}}
        metrics_path = tmp_path / "reports" / "metrics" / "eval_libero@lada.json"
        eval_metrics = {"variant": "lada", "suite": {"libero_goal": {"success_rate": 0.5, "ci_low": 0.1,
                                                                     "ci_high": 0.9, "n": 4}}}
        with T.parent_run("repro") as parent_id:
            assert os.environ[T.PARENT_ENV] == parent_id
            with T.stage_run("pretrain", "lada", params, keys=["seed", "pretrain"],
                             curve_path=tmp_path / "reports/curves/pretrain@lada.csv") as run:
                for step in range(3):
                    run.log_fn({"loss": {"il": 1.0 / (step + 1), "cl": 2.0}, "w_il": 0.25 * step}, step)
            pretrain_id = run.run_id
            # The second stage gets its parent from the environment, as a `dvc repro` child would.
            with T.stage_run("eval_libero", "lada", params, keys=["eval"]) as run2:
                run2.log_metrics_json(metrics_path, eval_metrics)
                ckpt = tmp_path / "models" / "model.pt"
                ckpt.parent.mkdir()
                ckpt.write_bytes(b"weights" * 100)
                # the model's metrics are the run's own keys (a second point of each, no new names)
                model_id = run2.log_checkpoint(ckpt, "lada-libero", metrics=eval_metrics,
                                               params={"model": {"chunk": 8}}, model_type="lada-finetune")
        assert T.PARENT_ENV not in os.environ

        exp = json.loads(urllib.request.urlopen(
            f"{uri}/api/2.0/mlflow/experiments/get-by-name?experiment_name=pipeline-test", timeout=10).read())
        exp_id = exp["experiment"]["experiment_id"]
        runs = _post(f"{uri}/api/2.0/mlflow/runs/search", {"experiment_ids": [exp_id], "max_results": 100})["runs"]
        by_name = {r["info"]["run_name"]: r for r in runs}
        assert sorted(by_name) == ["eval_libero@lada", "pretrain@lada", "repro"]
        assert all(r["info"]["status"] == "FINISHED" for r in runs)
        commit = P.git_info().commit
        for name, stage, keys in [("pretrain@lada", "pretrain", ["seed", "pretrain"]),
                                  ("eval_libero@lada", "eval_libero", ["eval"])]:
            r = by_name[name]
            tags = {t["key"]: t["value"] for t in r["data"]["tags"]}
            assert tags["stage"] == stage and tags["item"] == "lada"
            assert tags["mlflow.parentRunId"] == parent_id
            assert tags["git.commit"] == commit and tags["git.dirty"] in ("true", "false")
            assert tags["params.hash"] == P.params_hash(params, keys)
            assert tags["dvc.experiment"] == "exp-test"
        pre = {m["key"]: m["value"] for m in by_name["pretrain@lada"]["data"]["metrics"]}
        assert pre == {"loss.il": pytest.approx(1 / 3), "loss.cl": 2.0, "w_il": 0.5}   # latest values
        pre_params = {p["key"]: p["value"] for p in by_name["pretrain@lada"]["data"]["params"]}
        assert pre_params == {"seed": "3", "pretrain.steps": "3", "pretrain.lr": "0.001"}
        hist = json.loads(urllib.request.urlopen(
            f"{uri}/api/2.0/mlflow/metrics/get-history?run_id={pretrain_id}&metric_key=loss.il", timeout=10).read())
        assert [(m["step"], round(m["value"], 4)) for m in hist["metrics"]] == [(0, 1.0), (1, 0.5), (2, 0.3333)]
        # The DVC metrics JSON and the MLflow metrics are the same dict.
        on_disk = json.loads(metrics_path.read_text())
        host = on_disk.pop("host")   # the file also names what it ran on (a record, not a metric)
        assert host["cores"] >= 1 and host["packages"]["torch"]
        assert on_disk == eval_metrics
        ev = {m["key"]: m["value"] for m in by_name["eval_libero@lada"]["data"]["metrics"]}
        assert ev == T.numeric_items(on_disk) == {"suite.libero_goal.success_rate": 0.5, "suite.libero_goal.ci_low": 0.1,
                                                  "suite.libero_goal.ci_high": 0.9, "suite.libero_goal.n": 4.0}
        curve = (tmp_path / "reports/curves/pretrain@lada.csv").read_text().splitlines()
        assert curve[0] == "step,loss.cl,loss.il,w_il" and curve[3].startswith("2,2,0.333")
        arts = json.loads(urllib.request.urlopen(
            f"{uri}/api/2.0/mlflow/artifacts/list?run_id={run2.run_id}&path=metrics", timeout=10).read())
        assert [f["path"] for f in arts["files"]] == ["metrics/eval_libero@lada.json"]
        # The checkpoint is an external LoggedModel of its run: listed, not copied.
        from mlflow import MlflowClient
        model = MlflowClient(uri).get_logged_model(model_id)
        assert model.name == "lada-libero" and model.source_run_id == run2.run_id
        assert model.tags["lada.checkpoint.sha256"] == hashlib.sha256(b"weights" * 100).hexdigest()
        assert model.tags["lada.checkpoint"] == str(ckpt) and model.params == {"model.chunk": "8"}
        assert {m.key: m.value for m in model.metrics} == T.numeric_items(eval_metrics)
        assert not list((tmp_path / "art").rglob("model.pt"))
    finally:
        _stop(server)
        log.close()
    assert server.poll() is not None


def test_step_metrics_are_batched_and_all_reach_the_store_even_when_the_stage_fails(tmp_path, monkeypatch):
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("LADA_MLFLOW_EXPERIMENT", "batching-test")
    monkeypatch.delenv(T.PARENT_ENV, raising=False)
    calls = []
    original = MlflowClient.log_batch

    def counting(self, run_id, metrics=(), *a, **kw):
        calls.append(len(metrics))
        return original(self, run_id, metrics, *a, **kw)

    monkeypatch.setattr(MlflowClient, "log_batch", counting)
    steps = 450                                   # 3 metrics a step: 1350 values
    with pytest.raises(RuntimeError, match="boom at 449"):
        with T.stage_run("finetune", "lada", {"seed": 0}, keys=["seed"]) as run:
            for step in range(steps):
                run.log_fn({"L1": 1.0 / (step + 1), "lr": 0.1, "grad_norm": float(step)}, step)
            raise RuntimeError("boom at 449")
    metric_calls = [n for n in calls if n]
    assert sum(metric_calls) == 3 * steps and len(metric_calls) <= 3     # not one call per step
    client = MlflowClient(uri)
    hist = client.get_metric_history(run.run_id, "grad_norm")
    assert sorted(m.step for m in hist) == list(range(steps))            # the last batch was flushed
    assert client.get_run(run.run_id).info.status == "FAILED"


def test_every_stage_command_opens_an_mlflow_run():
    """Each `lada <stage>` DVC runs is one MLflow run (`stage_run`, directly or through a helper);
    `serve`, `serve-policy`, `ui` and `repro` are drivers, not stages (repro opens the parent run; a
    policy server and the MLflow UI are long-lived processes, not tracked stages)."""
    import importlib
    import inspect
    import pkgutil
    import re

    import pipeline.stages as stages

    helpers = {}
    missing = []
    for info in pkgutil.iter_modules(stages.__path__):
        mod = importlib.import_module(f"pipeline.stages.{info.name}")
        src = inspect.getsource(mod)
        # module-level helpers that open the run (train.py's _tracked), or call one that does
        # (train.py's _finetune_one), to a fixed point
        bodies = {m: inspect.getsource(getattr(mod, m)) for m in re.findall(r"^def (\w+)\(", src, re.M)}
        found = {m for m, b in bodies.items() if "stage_run(" in b}
        while True:
            more = {m for m, b in bodies.items() if m not in found and any(f"{h}(" in b for h in found)}
            if not more:
                break
            found |= more
        helpers[info.name] = found
        for name, fn in getattr(mod, "COMMANDS", {}).items():
            if name in ("serve", "serve-policy", "ui", "repro"):
                continue
            body = inspect.getsource(fn)
            if "stage_run(" not in body and not any(f"{h}(" in body for h in helpers[info.name]):
                missing.append(name)
    assert missing == []


def test_default_store_is_anchored_at_the_project_root_not_the_working_directory(tmp_path, monkeypatch):
    """Run from another folder (even one that looks like a project), the default store is still the
    checkout's mlflow.db; $LADA_ROOT moves it, $MLFLOW_TRACKING_URI replaces it."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("LADA_ROOT", raising=False)
    (tmp_path / "params.yaml").write_text("seed: 0\n")
    (tmp_path / "sub").mkdir()
    monkeypatch.chdir(tmp_path / "sub")
    root = Path(__file__).resolve().parent.parent
    assert T.tracking_uri() == f"sqlite:///{root / 'mlflow.db'}"
    monkeypatch.setenv("LADA_ROOT", str(tmp_path))
    assert T.tracking_uri() == f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert T.tracking_uri() == "http://127.0.0.1:5000"


_HOLD = """
import sys, time
from pipeline import tracking as T
with T.stage_run("held", "x", {}):
    print("ready", flush=True)
    time.sleep(120)
"""


def _held_run(uri: str, sig: int) -> int:
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri}
    proc = subprocess.Popen([sys.executable, "-c", _HOLD], env=env, stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parent.parent)
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(sig)
        return proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_signals_failures_and_stale_runs_never_leave_a_run_running(tmp_path, monkeypatch):
    """SIGTERM ends the run KILLED (exit 143); a failing stage's run is FAILED and tagged with the
    error; a run left RUNNING by SIGKILL is closed KILLED when the same stage runs again."""
    from mlflow.tracking import MlflowClient
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    client = MlflowClient(uri)

    def runs() -> dict:
        exp = client.get_experiment_by_name(T.DEFAULT_EXPERIMENT)
        return {r.info.run_id: r for r in client.search_runs([exp.experiment_id])}

    assert _held_run(uri, signal.SIGTERM) == 128 + signal.SIGTERM
    (killed,) = runs().values()
    assert killed.info.status == "KILLED" and killed.data.tags["error"] == "killed by SIGTERM"
    with pytest.raises(ValueError):
        with T.stage_run("held", "y", {}):
            raise ValueError("boom\nsecond line")
    failed = [r for r in runs().values() if r.info.run_name == "held@y"][0]
    assert failed.info.status == "FAILED" and failed.data.tags["error"] == "ValueError: boom second line"
    _held_run(uri, signal.SIGKILL)
    stale = [r for r in runs().values() if r.info.run_name == "held@x" and r.info.status == "RUNNING"]
    assert len(stale) == 1
    with T.stage_run("held", "x", {}):
        pass
    now = runs()
    assert now[stale[0].info.run_id].info.status == "KILLED" and "closed when held@x ran again" in \
        now[stale[0].info.run_id].data.tags["error"]
    assert all(r.info.status != "RUNNING" for r in now.values())


def test_the_experiment_opens_in_the_training_view_and_failures_carry_the_error(tmp_path, monkeypatch):
    """MLflow 3's UI picks an experiment's page from its kind tag; an untagged one may open on the
    GenAI traces page. New and pre-existing experiments both get the training kind."""
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.delenv(T.PARENT_ENV, raising=False)
    client = MlflowClient(uri)
    old = client.create_experiment("made-by-hand")                      # no kind tag
    for name in ("made-by-hand", "kind-test"):
        monkeypatch.setenv("LADA_MLFLOW_EXPERIMENT", name)
        with pytest.raises(ValueError, match="bad input"):
            with T.stage_run("eval_libero", "lada", {"seed": 0}, keys=["seed"]) as run:
                raise ValueError("bad input")
        exp = client.get_experiment_by_name(name)
        assert exp.tags.get("mlflow.experimentKind") == "custom_model_development", name
        r = client.get_run(run.run_id)
        assert r.info.status == "FAILED" and "bad input" in r.data.tags.get("error", "")
    assert client.get_experiment_by_name("made-by-hand").experiment_id == old


def test_ui_address_opens_the_experiment_in_classic_mode_on_its_training_runs(tmp_path, monkeypatch):
    """MLflow 3's UI reads its mode from ``workflowType`` in the address, else the browser's stored
    choice, else GenAI (its JS bundle: the kind tag alone does not decide a fresh browser's page):
    the address `lada ui` prints names the mode, the experiment and the training-runs filter,
    and the filter is one the store accepts."""
    from urllib.parse import parse_qs, urlsplit

    from mlflow.tracking import MlflowClient

    from pipeline import tagging
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    monkeypatch.setenv("LADA_MLFLOW_EXPERIMENT", "ui-test")
    MlflowClient(uri).create_experiment("someone-else")                 # ids are not always 1
    address = tagging.ui_address("http://127.0.0.1:5123", uri)
    exp = MlflowClient(uri).get_experiment_by_name("ui-test").experiment_id
    route, _, query = urlsplit(address).fragment.partition("?")
    assert address.startswith("http://127.0.0.1:5123/#/") and route == f"/experiments/{exp}/runs"
    q = parse_qs(query)
    assert q["workflowType"] == ["machine_learning"]
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.delenv(T.PARENT_ENV, raising=False)
    ids = {}
    for stage in ("pretrain", "finetune", "eval_libero", "features"):
        with T.stage_run(stage, "lada", {"seed": 0}, keys=["seed"]) as run:
            ids[stage] = run.run_id
    found = {r.info.run_id for r in MlflowClient(uri).search_runs([exp], filter_string=q["searchFilter"][0])}
    assert found == {ids["pretrain"], ids["finetune"]}


def test_with_tracking_off_a_stage_still_writes_its_dvc_outputs_and_touches_no_store(tmp_path, monkeypatch):
    """pipeline.outputs writes the metrics JSON and the curve CSV; MLflow only mirrors them."""
    monkeypatch.setenv(T.TRACKING_ENV, "0")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:9")      # would fail if it were used
    monkeypatch.chdir(tmp_path)
    curve = tmp_path / "reports" / "curves" / "x.csv"
    with T.parent_run("repro") as parent:
        with T.stage_run("finetune", "lada", {"seed": 0}, keys=["seed"], curve_path=curve) as run:
            for step in (1, 2):
                run.log_fn({"L1": 1.0 / step, "nested": {"a": step}}, step)
            run.log_metrics_json(tmp_path / "reports" / "metrics" / "x.json", {"heldout": {"l1": 0.5}, "n": 3})
            ckpt = tmp_path / "model.pt"
            ckpt.write_bytes(b"w")
            assert run.log_checkpoint(ckpt, "m") is None and run.run_id is None
    assert parent == ""
    written = json.loads((tmp_path / "reports" / "metrics" / "x.json").read_text())
    assert written.pop("host")["cores"] >= 1                 # what the numbers ran on (lada.hostinfo)
    assert written == {"heldout": {"l1": 0.5}, "n": 3}
    assert curve.read_text().splitlines() == ["step,L1,nested.a", "1,1,1", "2,0.5,2"]
    assert not list(tmp_path.rglob("mlflow.db")) and not (tmp_path / "mlartifacts").exists()


_FIRST_TOUCH = """
import sys, time
from pipeline import tracking as T
import mlflow  # noqa: F401  (imported before the start line, so every process starts at once)
start = float(sys.argv[1])
time.sleep(max(0.0, start - time.time()))
print(T._experiment_id(sys.argv[2]))
"""


def test_stages_that_start_together_on_a_new_sqlite_store_all_get_the_experiment(tmp_path):
    """Two stages of `lada repro` (or of a Prefect flow) often open a fresh mlflow.db at the same
    moment. MLflow creates the schema on first touch and two processes doing it at once crashed one
    with 'duplicate column name' (seen on 2026-12-21); the store's first touch is serialised."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    start = time.time() + 12.0           # after every process has imported mlflow (~3-6 s here)
    env = {**os.environ, "MLFLOW_TRACKING_URI": uri}
    procs = [subprocess.Popen([sys.executable, "-c", _FIRST_TOUCH, str(start), uri], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(4)]
    outs = [p.communicate(timeout=120) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-2000:]
    ids = {out.strip().splitlines()[-1] for out, _ in outs}
    assert len(ids) == 1, ids            # one experiment, whichever process made it
