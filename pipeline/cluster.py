"""Prefect flows on a distributed engine: evaluation episodes and the ablation sweep on a Dask cluster.

``eval_episodes`` splits one checkpoint's evaluation into shards of (task, a few init states),
runs each shard as a Prefect task that calls lada's evaluator on that subset
(:func:`lada.sim.rollout.evaluate`, in the task's process), and merges the shards' records into the
``episodes.parquet`` and ``summary.json`` that ``lada eval`` writes (the same records, episode keys
and episode config hashes). ``ablations_cluster`` runs :func:`pipeline.flows.ablations` with the
chosen task runner. The engine is an option of both flows (:func:`task_runner`):

* ``engine="process"``: Prefect's ``ProcessPoolTaskRunner`` on this machine (``workers`` processes);
* ``engine="dask", address="tcp://HOST:8786"``: ``prefect_dask.DaskTaskRunner`` on an existing
  ``distributed`` cluster (``dask scheduler`` + ``dask worker``, see docs/cluster.md);
* ``engine="dask"`` without an address: a temporary ``distributed.LocalCluster`` of ``workers``
  single-threaded worker processes, closed when the flow ends.

Shared-workspace assumption: every worker sees the project at the same absolute path (the
checkpoint, the shard record files under ``<out>/shards/``, the stages' inputs and outputs), with
the same environment installed. Only orchestration lives here; every episode is lada's.
"""

from __future__ import annotations

import functools
import logging
import os
import socket
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.exceptions import MissingContextError

from pipeline.flows import EVAL_RETRIES, ablations

ENGINES = ("process", "dask")
SHARD_SIZE = 10                  # init states of one task a shard evaluates (one env build, one policy load)
CONNECT_TIMEOUT_S = 10.0


def _logger() -> Any:
    try:
        return get_run_logger()
    except MissingContextError:                # called outside a flow run
        return logging.getLogger("pipeline.cluster")


def check_scheduler(address: str, timeout: float = CONNECT_TIMEOUT_S) -> int:
    """Connect to the Dask scheduler at ``address``; the number of workers it has now.
    ``ValueError`` in one line when none answers within ``timeout`` s or the address is malformed."""
    import socket

    from distributed import Client
    from distributed.comm import parse_address
    from distributed.comm.addressing import parse_host_port
    try:
        # a plain TCP probe first: refused or unroutable addresses fail here, in one line, without
        # starting Dask's client IO loop (whose start-up alone can outlast its own 10 s wait on a
        # loaded machine and then fails with a bare AssertionError)
        scheme, loc = parse_address(address)
        if scheme in ("tcp", "tls"):
            host, port = parse_host_port(loc)
            with socket.create_connection((host, port), timeout=timeout):
                pass
        with Client(address, timeout=timeout) as client:
            return len(client.scheduler_info(n_workers=-1).get("workers", {}))
    except (OSError, TimeoutError, ValueError, TypeError, AssertionError) as e:
        msg = " ".join(str(e).split()) or type(e).__name__
        raise ValueError(f"no Dask scheduler at {address!r}: {msg}") from None


def task_runner(engine: str = "process", address: str | None = None, workers: int | None = None,
                connect_timeout: float = CONNECT_TIMEOUT_S) -> Any:
    """The Prefect task runner for ``engine`` (see the module docstring). An ``address`` is checked
    at once (:func:`check_scheduler`); ``workers`` sizes the process pool or the temporary cluster."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {list(ENGINES)}, got {engine!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    if address is not None and engine != "dask":
        raise ValueError(f"address {address!r} names a Dask scheduler: it needs engine='dask', not {engine!r}")
    if engine == "process":
        from prefect.task_runners import ProcessPoolTaskRunner
        return ProcessPoolTaskRunner(max_workers=workers)
    from prefect_dask import DaskTaskRunner
    if address is not None:
        if workers is not None:
            raise ValueError("workers sizes a temporary cluster; an existing one (address) has its own workers")
        n = check_scheduler(address, connect_timeout)
        if n == 0:
            _logger().warning("the Dask scheduler at %s has no workers yet; tasks wait for one", address)
        return DaskTaskRunner(address=address)
    return DaskTaskRunner(cluster_class="distributed.LocalCluster",
                          cluster_kwargs={"n_workers": workers or os.cpu_count() or 1, "threads_per_worker": 1,
                                          "processes": True, "dashboard_address": None})


def plan_shards(tasks: list[Any], inits: list[int] | None, shard_size: int = SHARD_SIZE) -> list[dict[str, Any]]:
    """Shards of at most ``shard_size`` init states of one task, in task order: ``{"name", "suite",
    "task_id", "inits"}``. ``inits``: the init indices of every task (None: each task's all)."""
    if isinstance(shard_size, bool) or not isinstance(shard_size, int) or shard_size < 1:
        raise ValueError(f"shard_size must be an integer >= 1, got {shard_size!r}")
    shards = []
    for t in tasks:
        idx = list(range(t.num_inits)) if inits is None else list(inits)
        for k in range(0, len(idx), shard_size):
            part = idx[k:k + shard_size]
            shards.append({"name": f"{t.suite}__{t.task_id}__{part[0]}-{part[-1]}", "suite": t.suite,
                           "task_id": t.task_id, "inits": part})
    return shards


def _where() -> dict[str, Any]:
    """Where a shard ran: host, pid and, on a Dask worker, the worker's address."""
    try:
        from distributed import get_worker
        worker = get_worker().address
    except (ImportError, ValueError):
        worker = None
    return {"host": socket.gethostname(), "pid": os.getpid(), "worker": worker}


@task(name="eval-shard", task_run_name="{name}", retries=EVAL_RETRIES, retry_delay_seconds=2)
def eval_shard(name: str, checkpoint: str, policy_id: str, suite: str, task_id: int, inits: list[int],
               protocol: dict[str, Any] | None, out_dir: str) -> dict[str, Any]:
    """One shard through lada's evaluator in this process (its env cache kept for the next shard of
    the same task); records in ``<out_dir>/<name>.parquet``, so a retried shard resumes."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from lada.policy import load_policy
    from lada.sim.base import get_suite
    from lada.sim.rollout import KEY, episode_key, evaluate, read_records

    spec = next(t for t in get_suite(suite) if t.task_id == task_id)
    out = Path(out_dir) / f"{name}.parquet"
    summary = evaluate(functools.partial(load_policy, checkpoint), [spec], protocol, workers=0,
                       out_parquet=out, inits=inits, policy_id=policy_id)
    wanted = set(summary["episodes"])
    records = [r for r in read_records(out) if episode_key(r) in wanted]
    records.sort(key=lambda r: tuple(r[k] for k in KEY))
    return {"name": name, "records": records, "protocol": summary["protocol"], **_where()}


@flow(name="eval-shards", log_prints=True)
def _eval_shards(shards: list[dict[str, Any]], checkpoint: str, policy_id: str,
                 protocol: dict[str, Any] | None, out_dir: str) -> list[dict[str, Any]]:
    """Every shard as a task of this flow run's task runner; their results in shard order."""
    futures = [eval_shard.submit(s["name"], checkpoint, policy_id, s["suite"], s["task_id"], s["inits"],
                                 protocol, out_dir) for s in shards]
    return [f.result() for f in futures]


def _request(benchmark: str, variant: str, suites: list[str] | None, tasks: Any, trials: int | None,
             workers: int, params: dict[str, Any], checkpoint: Path) -> tuple[list[str], Any, Any]:
    """``lada eval``'s own argument checks and defaults (params ``eval.<benchmark>``); its one-line
    refusal becomes a ``ValueError``. Returns (suites, task ids per suite or None, trials)."""
    import contextlib
    import io

    import typer

    from pipeline.stages.evaluate import BENCHMARKS, _suites_for, check_request

    if benchmark not in BENCHMARKS:
        raise ValueError(f"benchmark must be one of {list(BENCHMARKS)}, got {benchmark!r}")
    section = (params.get("eval") or {}).get(benchmark) or {}
    try:
        chosen = _suites_for(benchmark, suites, section)
    except typer.BadParameter as e:
        raise ValueError(str(e)) from None
    task_ids = tasks if tasks is not None else section.get("tasks")
    if task_ids is not None and not isinstance(task_ids, dict):
        task_ids = {s: list(task_ids) for s in chosen}
    n_trials = trials if trials is not None else section.get("trials")
    said = io.StringIO()
    try:
        with contextlib.redirect_stderr(said):
            check_request(benchmark, variant, chosen, task_ids, n_trials, workers, params, checkpoint)
    except typer.Exit:
        raise ValueError(said.getvalue().strip().removeprefix("lada eval: ") or "bad evaluation request") from None
    return chosen, task_ids, n_trials


def _protocol(params: dict[str, Any], benchmark: str, suites: list[str],
              overrides: dict[str, Any] | None) -> dict[str, Any] | None:
    """The protocol overrides ``lada eval`` applies: params ``render``, the benchmark's
    ``render.image_size``, then params ``eval.<benchmark>.protocol``, then ``overrides``."""
    from pipeline.params import image_size, render_options

    size = image_size(params, suites[0])           # render.image_size.<benchmark>: one size a benchmark
    section = (params.get("eval") or {}).get(benchmark) or {}
    return {**render_options(params), **({"image_size": size} if size else {}),
            **(section.get("protocol") or {}), **(overrides or {})} or None


@flow(name="eval-episodes", log_prints=True)
def eval_episodes(checkpoint: str, benchmark: str, variant: str, out: str, suites: list[str] | None = None,
                  tasks: list[int] | dict[str, list[int]] | None = None, trials: int | None = None,
                  shard_size: int = SHARD_SIZE, engine: str = "process", address: str | None = None,
                  workers: int | None = None, protocol: dict[str, Any] | None = None,
                  params_file: str | None = None, project_dir: str = ".", metrics: str | None = None,
                  track: bool = True) -> dict[str, Any]:
    """Evaluate one fine-tuned checkpoint, its episodes fanned out as Prefect tasks on ``engine``.

    checkpoint, benchmark, variant, suites, tasks (ids, or {suite: ids}), trials: as ``lada eval``
    (defaults from params ``eval.<benchmark>``; relative paths are under ``project_dir``). out: folder
    for ``episodes.parquet`` (the merged records), ``summary.json`` and ``shards/`` (each shard's
    records: what a rerun resumes from). shard_size: init states per task a shard runs. engine,
    address, workers: see :func:`task_runner` (workers default: params ``eval.<benchmark>.workers``,
    else the CPU count; not used with an address). protocol: overrides on top of the params'.
    metrics: also write the summary there (as ``lada eval``'s DVC metrics JSON). track: one MLflow
    run ``eval_<benchmark>@<variant>`` with the summary's numbers. Returns the summary, which adds
    ``engine``: the engine, the address, and the shards and episodes each worker ran.
    """
    from lada.policy import checkpoint_inputs, load_policy
    from lada.sim.base import get_suite
    from lada.sim.rollout import KEY, policy_identity, summarize, write_records
    from pipeline import outputs
    from pipeline.params import load_params
    from pipeline.stages.evaluate import _parse_run, provenance, replica

    logger = _logger()
    root = Path(project_dir).resolve()
    params = load_params(root / "params.yaml", overlay=params_file) if (root / "params.yaml").exists() else {}
    section = (params.get("eval") or {}).get(benchmark) or {}
    if workers is None and address is None:
        workers = int(section.get("workers") or os.cpu_count() or 1)
    runner = task_runner(engine, address, workers)          # bad options fail before any episode
    ck = (root / checkpoint).resolve()
    run_name, variant = variant, _parse_run(variant)[0]     # lada eval's run names: lada-s1 too
    chosen, task_ids, n_trials = _request(benchmark, variant, suites, tasks, trials, workers or 1, params, ck)
    variant, seed, tags = replica(run_name, ck)              # after _request: a missing file is its error
    specs = [t for s in chosen for t in get_suite(s) if task_ids is None or t.task_id in task_ids.get(s, [])]
    shards = plan_shards(specs, list(range(n_trials)) if n_trials else None, shard_size)
    out_dir = (root / out).resolve()
    (out_dir / "shards").mkdir(parents=True, exist_ok=True)
    policy_id = policy_identity(functools.partial(load_policy, str(ck)))   # hashed once, not per shard
    proto = _protocol(params, benchmark, chosen, protocol)
    logger.info("%s@%s: %d episodes in %d shards on %s%s", benchmark, run_name,
                sum(len(s["inits"]) for s in shards), len(shards), engine, f" at {address}" if address else "")

    def run_all(run: Any) -> dict[str, Any]:
        results = _eval_shards.with_options(task_runner=runner)(shards, str(ck), policy_id, proto,
                                                                str(out_dir / "shards"))
        records = sorted((r for res in results for r in res["records"]), key=lambda r: tuple(r[k] for k in KEY))
        write_records(out_dir / "episodes.parquet", records)
        per_suite_protocol: dict[str, Any] = {}
        for res in results:                      # in task order, as lada eval's summary has it
            per_suite_protocol.update(res["protocol"])
        ran: dict[str, dict[str, Any]] = {}      # a list in the summary: addresses are no metric names
        for res in results:
            where = res["worker"] or f"{res['host']}:{res['pid']}"
            ran.setdefault(where, {"worker": where, "shards": 0, "episodes": 0})
            ran[where]["shards"] += 1
            ran[where]["episodes"] += len(res["records"])
        result = {"benchmark": benchmark, "variant": variant, "run": run_name, "checkpoint": str(checkpoint),
                  **provenance(params), "suites": chosen, "tasks": task_ids, "trials_per_task": n_trials,
                  "policy_inputs": list(checkpoint_inputs(ck)), "train_seed": seed,
                  **summarize(records, protocol=per_suite_protocol),
                  "engine": {"engine": engine, "address": address, "shards": len(shards), "ran_on": list(ran.values())}}
        outputs.write_metrics(out_dir / "summary.json", result)
        if run is not None and metrics:
            run.log_metrics_json(root / metrics, result)
        elif run is not None:
            run.log_metrics(result)
        elif metrics:
            outputs.write_metrics(root / metrics, result)
        return result

    if track:
        from pipeline import tracking
        with tracking.stage_run(f"eval_{benchmark}", run_name, params, keys=[k for k in ("profile", "eval") if k in params],
                                tags=tags) as run:
            result = run_all(run)
    else:
        result = run_all(None)
    logger.info("%s@%s: overall %.3f over %d episodes -> %s", benchmark, run_name,
                result["overall"]["success_rate"], result["overall"]["episodes"], out_dir)
    return result


@flow(name="ablations-cluster", log_prints=True)
def ablations_cluster(engine: str = "dask", address: str | None = None, workers: int | None = None,
                      variants: list[str] | None = None, benchmarks: list[str] | None = None,
                      seeds: list[int] | None = None, params_file: str | None = None, project_dir: str = ".",
                      force: bool = False, track: bool = True) -> dict[str, list[str]]:
    """:func:`pipeline.flows.ablations` (same parameters, same result) with its stages on ``engine``
    (see :func:`task_runner`); DVC itself still runs only in this flow's process."""
    runner = task_runner(engine, address, workers)
    return ablations.with_options(task_runner=runner)(variants=variants, benchmarks=benchmarks, seeds=seeds,
                                                      params_file=params_file, project_dir=project_dir,
                                                      force=force, track=track)


def serve() -> None:
    """Serve every deployment of the project from this process (blocks; what ``lada serve``
    starts): ``ablations/ablations``, ``repro/repro``, ``eval-episodes/eval-episodes`` and
    ``ablations-cluster/ablations-cluster``. Needs PREFECT_API_URL."""
    from prefect import serve as prefect_serve
    from prefect.deployments.runner import EntrypointType
    # the imported modules' flows (not __main__'s): the flow-run process loads them by module path
    from pipeline import cluster, flows
    prefect_serve(*(f.to_deployment(name=f.name, entrypoint_type=EntrypointType.MODULE_PATH)
                    for f in (flows.ablations, flows.repro, cluster.eval_episodes, cluster.ablations_cluster)))


if __name__ == "__main__":
    import sys
    if sys.argv[1:] != ["serve"]:
        raise SystemExit("usage: python -m pipeline.cluster serve")
    serve()
