"""pipeline.cluster: evaluation episodes and the ablation sweep as Prefect tasks on a real Dask
cluster (``distributed.LocalCluster``, 2 worker processes), checked against lada's process pool."""

from __future__ import annotations

import functools
import os
import socket
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from pipeline.cluster import eval_episodes, plan_shards, task_runner  # noqa: E402

SHORT = {"max_steps": 8, "num_wait_steps": 2}
TINY = dict(batch_size=8, steps=1, eval_every=100, eval_batches=1, checkpoint_every=100, optim={"warmup_steps": 1})


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_runner_selection_and_bad_options_fail_in_one_line():
    from prefect.task_runners import ProcessPoolTaskRunner
    from prefect_dask import DaskTaskRunner

    pool = task_runner("process", workers=3)
    assert isinstance(pool, ProcessPoolTaskRunner) and pool._max_workers == 3
    temp = task_runner("dask", workers=2)
    assert isinstance(temp, DaskTaskRunner) and temp.address is None
    assert temp.cluster_kwargs == {"n_workers": 2, "threads_per_worker": 1, "processes": True,
                                   "dashboard_address": None}
    for kwargs, match in [({"engine": "ray"}, "engine must be one of"),
                          ({"engine": "process", "address": "tcp://127.0.0.1:8786"}, "needs engine='dask'"),
                          ({"engine": "dask", "workers": 0}, "workers must be an integer >= 1"),
                          ({"engine": "dask", "address": "no-port"}, "no Dask scheduler at 'no-port'"),
                          ({"engine": "dask", "address": f"tcp://127.0.0.1:{_closed_port()}", "connect_timeout": 2},
                           "no Dask scheduler at 'tcp://127.0.0.1:")]:
        with pytest.raises(ValueError, match=match) as e:
            task_runner(**kwargs)
        assert "\n" not in str(e.value), str(e.value)


def test_shards_cover_each_episode_once_in_task_order():
    tasks = [SimpleNamespace(suite="libero_object", task_id=3, num_inits=5),
             SimpleNamespace(suite="libero_object", task_id=1, num_inits=5)]
    shards = plan_shards(tasks, [0, 1, 2], shard_size=2)
    assert [(s["name"], s["inits"]) for s in shards] == [
        ("libero_object__3__0-1", [0, 1]), ("libero_object__3__2-2", [2]),
        ("libero_object__1__0-1", [0, 1]), ("libero_object__1__2-2", [2])]
    assert sum(len(s["inits"]) for s in plan_shards(tasks, None, 4)) == 10
    with pytest.raises(ValueError, match="shard_size"):
        plan_shards(tasks, None, 0)


def test_eval_flow_refuses_bad_requests_before_any_episode(tmp_path):
    """``lada eval``'s own checks, as one-line ValueErrors; nothing is written."""
    bad_ck = tmp_path / "model.pt"
    bad_ck.write_bytes(b"not a checkpoint")
    run = functools.partial(eval_episodes.fn, checkpoint=str(bad_ck), benchmark="libero", variant="lada",
                            out="out", suites=["libero_object"], project_dir=str(tmp_path), track=False)
    for kwargs, match in [({"tasks": [99]}, "libero_object has no task"),
                          ({"variant": "nope"}, "--variant 'nope' is not a variant"),
                          ({"suites": ["Stack_D0"]}, "not libero suites"),
                          ({"benchmark": "other"}, "benchmark must be one of"),
                          ({"tasks": [0]}, "bad checkpoint"),
                          ({"engine": "dask", "address": f"tcp://127.0.0.1:{_closed_port()}"}, "no Dask scheduler")]:
        with pytest.raises(ValueError, match=match) as e:
            run(**kwargs)
        assert "\n" not in str(e.value), str(e.value)
    assert not (tmp_path / "out").exists()


# ---- a real cluster and a Prefect API (one each for the module: both take a while to start) ----

@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster
    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as c:
        yield c


@pytest.fixture(scope="module")
def prefect_api():
    from prefect.testing.utilities import prefect_test_harness
    with prefect_test_harness(server_startup_timeout=300):
        yield


@pytest.fixture(scope="module")
def finetuned(tmp_path_factory) -> Path:
    import torch
    from train_fixtures import FinetuneItems

    from lada.train import FinetuneConfig, finetune
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("ft")
    finetune(FinetuneConfig(model={"chunk": 4}, **TINY), out, train_data=FinetuneItems(16, chunk=4),
             heldout_data=FinetuneItems(8, chunk=4, seed=1))
    return out / "model.pt"


def _ran(cluster, prefix: str) -> int:
    """How many tasks named ``prefix`` the cluster's scheduler has finished."""
    tp = cluster.scheduler.task_prefixes.get(prefix)
    done = ("memory", "released", "forgotten")
    return 0 if tp is None else sum(n for state, n in tp.state_counts.items() if state in done)


def _comparable(records):
    return sorted(({k: v for k, v in r.items() if k != "seconds"} for r in records),
                  key=lambda r: (r["suite"], r["task_id"], r["init_index"]))


@pytest.mark.slow
def test_dask_cluster_episodes_equal_the_process_pools(finetuned, cluster, prefect_api, tmp_path):
    """4 episodes (2 LIBERO tasks x 2 init states) of a tiny fine-tuned checkpoint: through lada's
    own process pool (what ``lada eval`` runs), through the flow on the 2-worker Dask cluster and
    through the flow on Prefect's process pool. Same episode keys, outcomes, steps, failure reasons
    and episode configs; the Dask shards ran on both cluster workers, none in this process."""
    from lada.policy import load_policy
    from lada.sim.base import get_suite
    from lada.sim.rollout import evaluate, read_records

    tasks = [t for t in get_suite("libero_object") if t.task_id in (0, 1)]
    t0 = time.monotonic()
    ref = evaluate(functools.partial(load_policy, str(finetuned)), tasks, SHORT, workers=2,
                   out_parquet=tmp_path / "ref" / "episodes.parquet", inits=[0, 1])
    t_ref = time.monotonic() - t0
    common = dict(checkpoint=str(finetuned), benchmark="libero", variant="lada", suites=["libero_object"],
                  tasks=[0, 1], trials=2, shard_size=1, protocol=SHORT, project_dir=str(tmp_path))
    t0 = time.monotonic()
    on_dask = eval_episodes(out="dask", engine="dask", address=cluster.scheduler_address,
                            metrics="metrics/eval.json", track=True, **common)
    t_dask = time.monotonic() - t0
    t0 = time.monotonic()
    on_pool = eval_episodes(out="pool", engine="process", workers=2, track=False, **common)
    t_pool = time.monotonic() - t0
    print(f"lada pool {t_ref:.1f} s, flow on dask {t_dask:.1f} s, flow on process pool {t_pool:.1f} s")

    keys = {f"libero_object/{t}/{i}" for t in (0, 1) for i in (0, 1)}
    assert set(ref["episodes"]) == keys
    for got in (on_dask, on_pool):
        assert got["episodes"] == ref["episodes"]
        for k in ("overall", "per_suite", "per_task", "failure_reasons", "protocol"):
            assert got[k] == ref[k], k
    want = _comparable(read_records(tmp_path / "ref" / "episodes.parquet"))
    assert len(want) == 4 and all(r["steps"] > 0 for r in want)
    assert _comparable(read_records(tmp_path / "dask" / "episodes.parquet")) == want
    assert _comparable(read_records(tmp_path / "pool" / "episodes.parquet")) == want
    import json
    assert json.loads((tmp_path / "metrics" / "eval.json").read_text()) == json.loads(
        (tmp_path / "dask" / "summary.json").read_text())

    workers = set(cluster.scheduler_info["workers"])
    ran = on_dask["engine"]["ran_on"]
    assert {w["worker"] for w in ran} == workers and len(workers) == 2, ran     # both cluster workers, nothing else
    assert sum(w["episodes"] for w in ran) == 4 and on_dask["engine"]["shards"] == 4
    assert _ran(cluster, "eval_shard") >= 4                        # the scheduler saw them run
    pool_ran = on_pool["engine"]["ran_on"]
    assert sum(w["episodes"] for w in pool_ran) == 4
    assert all(not w["worker"].endswith(f":{os.getpid()}") for w in pool_ran), pool_ran   # pool processes, not this one


@pytest.mark.slow
def test_ablation_sweep_runs_its_stages_on_the_dask_cluster(cluster, prefect_api, tmp_path):
    """The toy DAG of tests/test_flows.py (its eval stage crashes once and is retried) through
    ``ablations_cluster`` on the cluster: every stage ran there and was ``dvc commit``-ted."""
    import json
    import subprocess

    from test_flows import BIN, _toy_project

    from pipeline.cluster import ablations_cluster

    root = tmp_path / "proj"
    _toy_project(root, tmp_path / "markers")
    before = _ran(cluster, "run_stage") + _ran(cluster, "run_eval_stage")
    out = ablations_cluster(engine="dask", address=cluster.scheduler_address, variants=["lada"],
                            benchmarks=["libero"], project_dir=str(root), track=False)
    assert out["ran"] == ["pretrain@lada", "finetune@lada-libero", "eval_libero@lada"]
    assert out["committed"] == out["ran"]
    assert _ran(cluster, "run_stage") + _ran(cluster, "run_eval_stage") - before >= 3
    assert (root / "models/pretrain/lada.txt").read_text() == "lada-3"
    assert [p.name for p in (tmp_path / "markers").iterdir()] == ["lada-libero"]       # crashed, retried
    st = subprocess.run([str(BIN / "dvc"), "status", "--json", "eval_libero@lada"], cwd=root,
                        capture_output=True, text=True, check=True)
    assert json.loads(st.stdout or "{}") == {}, st.stdout
