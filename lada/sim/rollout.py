"""The parallel, resumable evaluator: W worker processes, E envs per process, one record per episode.

Every finished episode is written at once as its own small Parquet part file
(``<out>.parts/<suite>__<task_id>__<init>__<seed>.parquet``, tmp + ``os.replace``), so a killed run
loses at most the episodes in flight; a rerun skips every recorded episode, and at the end all
records are merged (de-duplicated on the episode key) into ``out_parquet``, again atomically.
:func:`evaluate_all` runs several policies (checkpoints) through one pool.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable

from lada.sim.base import EvalProtocol, Policy, TaskSpec
from lada.sim.episode import (ConstantPolicy, episode, episode_config, factory_inputs, policy_identity, protocol_for,
                              run_episode)
from lada.sim.pool import LOCAL_CACHE, Runner, local_caches, run_pool
from lada.sim.records import KEY, RECORD_COLUMNS, episode_key, read_records, summarize, write_records
from lada.stats import wilson_interval

# The evaluator is split by concern: lada.sim.episode (one episode), lada.sim.records (part files,
# merge, summary), lada.sim.pool (the workers); this module plans and runs evaluations, and its
# public names stay importable from here.
__all__ = ["ConstantPolicy", "EvalRequest", "KEY", "LOCAL_CACHE", "RECORD_COLUMNS", "episode", "episode_config",
           "episode_key", "evaluate", "evaluate_all", "policy_identity", "read_records", "run_episode",
           "summarize", "wilson_interval"]


@dataclass(frozen=True)
class EvalRequest:
    """One policy on its tasks: the unit that :func:`evaluate_all` batches into one worker pool.

    ``policy_factory``: picklable zero-argument callable building the policy in a worker.
    ``inits``: init indices per task (default all). Records go to ``out_parquet`` (resumable).
    ``policy_id``: the policy's identity in the resume key (default :func:`policy_identity` of the
    factory: a checkpoint file's sha256). ``inputs``: the observation inputs the policy reads
    (default :func:`lada.sim.episode.factory_inputs` of the factory); with ``wrist_image`` its
    episodes' protocol renders the wrist camera (``EvalProtocol.wrist``)."""

    name: str
    policy_factory: Callable[[], Policy]
    tasks: list[TaskSpec]
    out_parquet: str | Path
    inits: list[int] | None = None
    video_dir: str | Path | None = None
    policy_id: str | None = None
    inputs: tuple[str, ...] | None = None


def evaluate(policy_factory: Callable[[], Policy], tasks: list[TaskSpec],
             protocol: EvalProtocol | dict | None = None, workers: int = 1,
             out_parquet: str | Path = "eval.parquet", inits: list[int] | None = None,
             video_dir: str | Path | None = None, videos_per_task: int = 0,
             progress: Callable[[dict[str, Any]], None] | None = None,
             worker_timeout_s: float = 3600.0, envs_per_worker: int = 1,
             policy_id: str | None = None) -> dict[str, Any]:
    """Evaluate a policy on every (task, init) episode; resumable; returns the summary dict.

    ``policy_factory`` is a picklable zero-argument callable that builds the policy inside each
    worker. ``protocol``: None (each task's own), an :class:`EvalProtocol`, or a dict of overrides
    applied to each task's protocol. ``workers=0`` runs in this process (no spawn; for tests and
    debugging). ``inits``: init indices per task (default all). ``progress`` is called with each new record.
    ``envs_per_worker``: envs each worker steps in lockstep, batching their policy queries.
    """
    request = EvalRequest("policy", policy_factory, tasks, out_parquet, inits, video_dir, policy_id)
    on_record = (lambda name, rec: progress(rec)) if progress else None
    return evaluate_all([request], protocol, workers, videos_per_task, on_record, worker_timeout_s,
                        envs_per_worker)["policy"]


def evaluate_all(requests: list[EvalRequest], protocol: EvalProtocol | dict | None = None, workers: int = 1,
                 videos_per_task: int = 0, progress: Callable[[str, dict[str, Any]], None] | None = None,
                 worker_timeout_s: float = 3600.0, envs_per_worker: int = 1) -> dict[str, dict[str, Any]]:
    """:func:`evaluate` for several policies at once, through ONE pool of ``workers`` processes.

    A study that rolls out many checkpoints on a few episodes each (the generalization study: one
    checkpoint per data ratio) would otherwise pay a pool start-up, a policy load and an env build
    per checkpoint and leave workers idle when a checkpoint has fewer episodes than workers. Jobs
    are ordered by task, so a worker keeps its env across checkpoints. Returns name -> summary;
    ``progress(name, record)`` is called with each new record. Each worker steps
    ``envs_per_worker`` envs and batches their policy queries (1: one env a worker).
    """
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    if int(envs_per_worker) < 1:
        raise ValueError(f"envs_per_worker must be >= 1, got {envs_per_worker}")
    envs_per_worker = int(envs_per_worker)
    names = [r.name for r in requests]
    if len(set(names)) != len(names):
        raise ValueError(f"evaluation request names must be unique, got {names}")
    jobs: list[tuple] = []
    parts: dict[str, str] = {}
    plans: dict[str, list[tuple[TaskSpec, EvalProtocol, list[int], str]]] = {}
    for req in requests:
        out = Path(req.out_parquet)
        part_dir = Path(str(out) + ".parts")
        part_dir.mkdir(parents=True, exist_ok=True)
        parts[req.name] = str(part_dir)
        plans[req.name] = _plan(req, protocol)
        done = {tuple(r[k] for k in KEY) for r in read_records(out)}
        for task, proto, idx, config in plans[req.name]:
            for rank, i in enumerate(idx):
                if (task.suite, task.task_id, i, proto.seed, config) not in done:
                    jobs.append((req.name, task, i, proto, bool(req.video_dir) and rank < videos_per_task, config))
    order = {n: k for k, n in enumerate(names)}
    jobs.sort(key=lambda j: (j[1].suite, j[1].task_id, order[j[0]], j[2]))   # stable per task
    factories = {r.name: r.policy_factory for r in requests}
    vdirs = {r.name: (str(r.video_dir) if r.video_dir else None) for r in requests}
    if jobs and workers == 0:
        pending = iter(jobs)
        on_done = (lambda job, rec: progress(job[0], rec)) if progress else None
        Runner(factories, local_caches(min(envs_per_worker, len(jobs))), parts, vdirs,
                on_done=on_done).run(lambda block: next(pending, None))
    elif jobs:
        # processes first, then envs: 4 jobs, 2 workers, E = 4 -> 2 workers x 2 envs
        n_workers = min(workers, len(jobs))
        run_pool(factories, jobs, n_workers, parts, vdirs, progress, worker_timeout_s,
                  min(envs_per_worker, math.ceil(len(jobs) / n_workers)))
    return {req.name: _merge(req, plans[req.name]) for req in requests}


def _merge(req: EvalRequest, plan: list[tuple[TaskSpec, EvalProtocol, list[int], str]]) -> dict[str, Any]:
    """Merge a request's part files into its one Parquet file (atomically), then summarise.
    Records of the request's tasks under another config (checkpoint, protocol) are dropped."""
    out = Path(req.out_parquet)
    current = {(t.suite, t.task_id): config for t, _, _, config in plan}
    all_records = sorted((r for r in read_records(out)
                          if current.get((r["suite"], r["task_id"]), r["config"]) == r["config"]),
                         key=lambda r: tuple(r[k] for k in KEY))
    write_records(out, all_records)          # merge parts into the one file, then drop the parts
    for f in Path(str(out) + ".parts").glob("*.parquet"):
        f.unlink()
    wanted = {(t.suite, t.task_id, i, proto.seed, config) for t, proto, idx, config in plan for i in idx}
    records = [r for r in all_records if tuple(r[k] for k in KEY) in wanted]
    return summarize(records, protocol={t.suite: asdict(proto) for t, proto, _, _ in plan})


def _plan(req: EvalRequest, protocol: EvalProtocol | dict | None) -> list[tuple[TaskSpec, EvalProtocol, list[int], str]]:
    """(task, its protocol, its init indices, its episode config hash) for each task of a request."""
    ident = req.policy_id or policy_identity(req.policy_factory)
    return [(task, proto, idx, episode_config(ident, task, proto)) for task, proto, idx in _episodes(req, protocol)]


def _episodes(req: EvalRequest, protocol: EvalProtocol | dict | None) -> list[tuple[TaskSpec, EvalProtocol, list[int]]]:
    """(task, its protocol, its init indices) for each task of a request; bad indices raise. A
    policy reading the wrist camera's frame gets it rendered (``wrist`` on in its protocol, which
    its episodes' config hash then records); every other policy keeps the protocol as given."""
    inputs = req.inputs if req.inputs is not None else factory_inputs(req.policy_factory)
    out = []
    for task in req.tasks:
        idx = list(range(task.num_inits)) if req.inits is None else list(req.inits)
        bad = [i for i in idx if not 0 <= i < task.num_inits]
        if bad:
            raise IndexError(f"{task.suite} task {task.task_id}: init indices {bad} outside [0, {task.num_inits})")
        proto = protocol_for(task, protocol)
        if "wrist_image" in inputs and not proto.wrist:
            proto = replace(proto, wrist=True)
        out.append((task, proto, idx))
    return out
