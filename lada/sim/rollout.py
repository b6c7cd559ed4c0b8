"""The parallel, resumable evaluator: W worker processes, one env per process, one record per episode.

Every finished episode is written at once as its own small Parquet part file
(``<out>.parts/<suite>__<task_id>__<init>__<seed>.parquet``, tmp + ``os.replace``), so a killed run
loses at most the episodes in flight; a rerun skips every recorded episode, and at the end all
records are merged (de-duplicated on the episode key) into ``out_parquet``, again atomically.
:func:`evaluate_all` runs several policies (checkpoints) through one pool.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import queue
import random
import sys
import time
import traceback
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from lada.sim.base import EvalProtocol, Policy, TaskSpec

RECORD_COLUMNS = ["suite", "task_id", "task", "init_index", "seed", "success", "steps", "seconds",
                  "failure_reason"]
KEY = ("suite", "task_id", "init_index", "seed")


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval for k successes in n trials; (0, 1) when n == 0."""
    if n < 0 or not 0 <= k <= n:
        raise ValueError(f"wilson_interval needs 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


class ConstantPolicy:
    """Returns the same chunk of K actions at every query: the evaluator's cost floor (benchmarks, tests)."""

    def __init__(self, action: tuple[float, ...] = (0, 0, 0, 0, 0, 0, -1), k: int = 8) -> None:
        self.chunk = np.tile(np.asarray(action, dtype=np.float64).reshape(1, 7), (k, 1))

    def predict(self, image: np.ndarray, instruction: str) -> np.ndarray:
        return self.chunk

    def __call__(self) -> "ConstantPolicy":      # a ConstantPolicy is its own picklable factory
        return self


def _seed_everything(seed: int) -> None:
    # Per episode, so results do not depend on which worker ran which episode.
    random.seed(seed)
    np.random.seed(seed)
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)


def _protocol_for(task: TaskSpec, protocol: EvalProtocol | dict | None) -> EvalProtocol:
    if protocol is None:
        return task.protocol
    if isinstance(protocol, EvalProtocol):
        return protocol
    return replace(task.protocol, **protocol)


def run_episode(env: Any, policy: Policy, task: TaskSpec, init_index: int, proto: EvalProtocol,
                frames: list[np.ndarray] | None = None) -> dict[str, Any]:
    """One episode: reset, wait steps, then query-render-execute K actions open-loop until done.

    Renders only at query steps (once per chunk). Policy exceptions become the record's
    ``failure_reason``; env exceptions propagate (the caller retries them once).
    """
    _seed_everything(proto.seed)
    t0 = time.perf_counter()
    env.reset(init_index)
    wait = np.asarray(proto.wait_action, dtype=np.float64)
    for _ in range(proto.num_wait_steps):
        env.step(wait)
    steps, success, reason = 0, False, ""
    while steps < proto.max_steps and not success:
        image = env.render()[proto.camera]
        if frames is not None:
            frames.append(image)
        try:
            chunk = np.asarray(policy.predict(image, task.instruction), dtype=np.float64)
            if chunk.ndim == 1:
                chunk = chunk[None]
            if chunk.ndim != 2 or chunk.shape[1] != 7 or chunk.shape[0] == 0:
                raise ValueError(f"policy returned actions of shape {chunk.shape}, expected (K, 7)")
            if not np.all(np.isfinite(chunk)):
                raise ValueError("policy returned non-finite actions")
        except Exception as e:  # a broken policy is a result, not a crash
            reason = f"policy error: {type(e).__name__}: {e}"
            break
        for a in chunk[: proto.action_chunk]:
            success = env.step(a)
            steps += 1
            if success or steps >= proto.max_steps:
                break
    if not success and not reason:
        reason = "timeout"
    return {"suite": task.suite, "task_id": task.task_id, "task": task.name, "init_index": int(init_index),
            "seed": int(proto.seed), "success": bool(success), "steps": int(steps),
            "seconds": float(time.perf_counter() - t0), "failure_reason": "" if success else reason}


def _part_path(parts: Path, rec: dict[str, Any]) -> Path:
    return parts / f"{rec['suite']}__{rec['task_id']}__{rec['init_index']}__{rec['seed']}.parquet"


def _write_records(path: Path, records: list[dict[str, Any]]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist(records, schema=_schema())
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def _schema() -> Any:
    import pyarrow as pa

    return pa.schema([("suite", pa.string()), ("task_id", pa.int32()), ("task", pa.string()),
                      ("init_index", pa.int32()), ("seed", pa.int32()), ("success", pa.bool_()),
                      ("steps", pa.int32()), ("seconds", pa.float64()), ("failure_reason", pa.string())])


def read_records(out_parquet: str | Path) -> list[dict[str, Any]]:
    """All records of a (possibly interrupted) run: the merged file plus any part files, one per key."""
    import pyarrow.parquet as pq

    out = Path(out_parquet)
    recs: dict[tuple, dict[str, Any]] = {}
    files = ([out] if out.exists() else []) + sorted(Path(str(out) + ".parts").glob("*.parquet"))
    for f in files:
        try:
            rows = pq.read_table(f).to_pylist()
        except Exception as e:
            raise ValueError(f"evaluation record file {f} is unreadable: {e}") from e
        for r in rows:
            recs[tuple(r[k] for k in KEY)] = r
    return list(recs.values())


def _save_video(video_dir: Path, task: TaskSpec, init_index: int, frames: list[np.ndarray], success: bool) -> None:
    import imageio.v2 as imageio

    video_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{task.suite}__{task.task_id:02d}__init{init_index:02d}__{'success' if success else 'fail'}"
    tmp = video_dir / f".{stem}.tmp.mp4"
    imageio.mimwrite(tmp, frames, fps=5, macro_block_size=1)   # one frame per query (K steps)
    os.replace(tmp, video_dir / f"{stem}.mp4")
    # A PNG strip of 8 evenly spaced frames: the MLflow UI previews images, not mp4.
    idx = np.linspace(0, len(frames) - 1, num=min(8, len(frames))).round().astype(int)
    tmp = video_dir / f".{stem}.tmp.png"
    imageio.imwrite(tmp, np.concatenate([frames[i] for i in idx], axis=1), format="png")
    os.replace(tmp, video_dir / f"{stem}.png")


class _EnvCache:
    """One env per process, rebuilt only when the task changes (env construction costs seconds)."""

    def __init__(self) -> None:
        self.key: tuple | None = None
        self.env: Any = None

    def get(self, task: TaskSpec, proto: EvalProtocol) -> Any:
        from lada.sim.base import make_env

        key = (task.suite, task.task_id, proto.image_size, proto.camera, proto.wrist, proto.reflections,
               proto.multisample)
        if key != self.key:
            self.drop()
            self.env = make_env(task, image_size=proto.image_size, camera=proto.camera, wrist=proto.wrist,
                                reflections=proto.reflections, multisample=proto.multisample)
            self.key = key
        return self.env

    def drop(self) -> None:
        if self.env is not None:
            try:
                self.env.close()
            except Exception:
                pass
        self.env, self.key = None, None


_LOCAL_CACHE = _EnvCache()          # in-process evaluation (workers=0) keeps its env between calls


def _episode_with_retry(cache: _EnvCache, policy: Policy, task: TaskSpec, init_index: int,
                        proto: EvalProtocol, want_video: bool) -> tuple[dict[str, Any], list[np.ndarray] | None]:
    """Run one episode; an env failure (MuJoCo instability, render error) is retried once on a fresh env."""
    last = ""
    for attempt in range(2):
        frames: list[np.ndarray] | None = [] if want_video else None
        try:
            env = cache.get(task, proto)
            return run_episode(env, policy, task, init_index, proto, frames), frames
        except Exception as e:
            last = f"env error (attempt {attempt + 1}): {type(e).__name__}: {e}"
            cache.drop()
    rec = {"suite": task.suite, "task_id": task.task_id, "task": task.name, "init_index": int(init_index),
           "seed": int(proto.seed), "success": False, "steps": 0, "seconds": 0.0, "failure_reason": last}
    return rec, None


def _do_job(cache: _EnvCache, policy: Policy | None, policy_error: str, job: tuple, parts: Path,
            video_dir: str | None) -> dict[str, Any]:
    _, task, init_index, proto, want_video = job
    if policy is None:
        rec = {"suite": task.suite, "task_id": task.task_id, "task": task.name, "init_index": int(init_index),
               "seed": int(proto.seed), "success": False, "steps": 0, "seconds": 0.0,
               "failure_reason": policy_error}
        frames = None
    else:
        rec, frames = _episode_with_retry(cache, policy, task, init_index, proto, want_video)
    if frames and video_dir:
        _save_video(Path(video_dir), task, init_index, frames, rec["success"])
    _write_records(_part_path(parts, rec), [rec])
    return rec


class _Policies:
    """The policies of one process, each built on first use from its request's factory (a worker
    of a batched evaluation may serve several checkpoints)."""

    def __init__(self, factories: dict[str, Callable[[], Policy]]) -> None:
        self.factories = factories
        self.built: dict[str, tuple[Policy | None, str]] = {}

    def get(self, name: str) -> tuple[Policy | None, str]:
        if name not in self.built:
            self.built[name] = _build_policy(self.factories[name])
        return self.built[name]


def _build_policy(policy_factory: Callable[[], Policy]) -> tuple[Policy | None, str]:
    try:
        return policy_factory(), ""
    except Exception as e:
        return None, f"policy factory error: {type(e).__name__}: {e}"


def _split_threads(threads: int) -> None:
    """Give this worker ``threads`` CPU threads for rendering and the policy.

    Each worker would otherwise start one llvmpipe render thread and one torch thread per core,
    so W workers on C cores run ~2·W·C threads; splitting the cores keeps them busy, not thrashing.
    llvmpipe reads LP_NUM_THREADS when its GL context is made (after this call); torch may already
    be imported (unpickling the policy factory), so its pool is resized directly."""
    os.environ.setdefault("LP_NUM_THREADS", str(threads))
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)


def _worker(wid: int, factories: dict[str, Callable[[], Policy]], jobs: Any, results: Any,
            parts: dict[str, str], video_dirs: dict[str, str | None], threads: int = 1) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    _split_threads(threads)
    policies = _Policies(factories)
    cache = _EnvCache()
    while True:
        job = jobs.get()
        if job is None:
            break
        name = job[0]
        results.put(("start", wid, _job_key(job)))
        try:
            policy, perr = policies.get(name)
            rec = _do_job(cache, policy, perr, job, Path(parts[name]), video_dirs[name])
        except Exception:
            results.put(("error", wid, traceback.format_exc()))
            continue
        results.put(("done", wid, (name, rec)))
    cache.drop()


def _job_key(job: tuple) -> tuple:
    name, task, init_index, proto, _ = job
    return (name, task.suite, task.task_id, init_index, proto.seed)


@dataclass(frozen=True)
class EvalRequest:
    """One policy on its tasks: the unit that :func:`evaluate_all` batches into one worker pool.

    ``policy_factory``: picklable zero-argument callable building the policy in a worker.
    ``inits``: init indices per task (default all). Records go to ``out_parquet`` (resumable)."""

    name: str
    policy_factory: Callable[[], Policy]
    tasks: list[TaskSpec]
    out_parquet: str | Path
    inits: list[int] | None = None
    video_dir: str | Path | None = None


def evaluate(policy_factory: Callable[[], Policy], tasks: list[TaskSpec],
             protocol: EvalProtocol | dict | None = None, workers: int = 1,
             out_parquet: str | Path = "eval.parquet", inits: list[int] | None = None,
             video_dir: str | Path | None = None, videos_per_task: int = 0,
             progress: Callable[[dict[str, Any]], None] | None = None,
             worker_timeout_s: float = 3600.0) -> dict[str, Any]:
    """Evaluate a policy on every (task, init) episode; resumable; returns the summary dict.

    ``policy_factory`` is a picklable zero-argument callable that builds the policy inside each
    worker. ``protocol``: None (each task's own), an :class:`EvalProtocol`, or a dict of overrides
    applied to each task's protocol. ``workers=0`` runs in this process (no spawn; for tests and
    debugging). ``inits``: init indices per task (default all). ``progress`` is called with each new record.
    """
    request = EvalRequest("policy", policy_factory, tasks, out_parquet, inits, video_dir)
    on_record = (lambda name, rec: progress(rec)) if progress else None
    return evaluate_all([request], protocol, workers, videos_per_task, on_record, worker_timeout_s)["policy"]


def evaluate_all(requests: list[EvalRequest], protocol: EvalProtocol | dict | None = None, workers: int = 1,
                 videos_per_task: int = 0, progress: Callable[[str, dict[str, Any]], None] | None = None,
                 worker_timeout_s: float = 3600.0) -> dict[str, dict[str, Any]]:
    """:func:`evaluate` for several policies at once, through ONE pool of ``workers`` processes.

    A study that rolls out many checkpoints on a few episodes each (the generalization study: one
    checkpoint per data ratio) would otherwise pay a pool start-up, a policy load and an env build
    per checkpoint and leave workers idle when a checkpoint has fewer episodes than workers. Jobs
    are ordered by task, so a worker keeps its env across checkpoints. Returns name -> summary;
    ``progress(name, record)`` is called with each new record.
    """
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    names = [r.name for r in requests]
    if len(set(names)) != len(names):
        raise ValueError(f"evaluation request names must be unique, got {names}")
    jobs: list[tuple] = []
    parts: dict[str, str] = {}
    for req in requests:
        out = Path(req.out_parquet)
        part_dir = Path(str(out) + ".parts")
        part_dir.mkdir(parents=True, exist_ok=True)
        parts[req.name] = str(part_dir)
        done = {tuple(r[k] for k in KEY) for r in read_records(out)}
        for task, proto, idx in _episodes(req, protocol):
            for rank, i in enumerate(idx):
                if (task.suite, task.task_id, i, proto.seed) not in done:
                    jobs.append((req.name, task, i, proto, bool(req.video_dir) and rank < videos_per_task))
    order = {n: k for k, n in enumerate(names)}
    jobs.sort(key=lambda j: (j[1].suite, j[1].task_id, order[j[0]], j[2]))   # stable per task
    factories = {r.name: r.policy_factory for r in requests}
    vdirs = {r.name: (str(r.video_dir) if r.video_dir else None) for r in requests}
    if jobs and workers == 0:
        policies = _Policies(factories)
        for job in jobs:
            policy, perr = policies.get(job[0])
            rec = _do_job(_LOCAL_CACHE, policy, perr, job, Path(parts[job[0]]), vdirs[job[0]])
            if progress:
                progress(job[0], rec)
    elif jobs:
        _run_pool(factories, jobs, min(workers, len(jobs)), parts, vdirs, progress, worker_timeout_s)
    return {req.name: _merge(req, protocol) for req in requests}


def _merge(req: EvalRequest, protocol: EvalProtocol | dict | None) -> dict[str, Any]:
    """Merge a request's part files into its one Parquet file (atomically), then summarise."""
    out = Path(req.out_parquet)
    all_records = sorted(read_records(out), key=lambda r: tuple(r[k] for k in KEY))
    _write_records(out, all_records)          # merge parts into the one file, then drop the parts
    for f in Path(str(out) + ".parts").glob("*.parquet"):
        f.unlink()
    episodes = _episodes(req, protocol)
    wanted = {(t.suite, t.task_id, i, proto.seed) for t, proto, idx in episodes for i in idx}
    records = [r for r in all_records if tuple(r[k] for k in KEY) in wanted]
    return summarize(records, protocol={t.suite: asdict(proto) for t, proto, _ in episodes})


def _episodes(req: EvalRequest, protocol: EvalProtocol | dict | None) -> list[tuple[TaskSpec, EvalProtocol, list[int]]]:
    """(task, its protocol, its init indices) for each task of a request; bad indices raise."""
    out = []
    for task in req.tasks:
        idx = list(range(task.num_inits)) if req.inits is None else list(req.inits)
        bad = [i for i in idx if not 0 <= i < task.num_inits]
        if bad:
            raise IndexError(f"{task.suite} task {task.task_id}: init indices {bad} outside [0, {task.num_inits})")
        out.append((task, _protocol_for(task, protocol), idx))
    return out


def _run_pool(factories: dict[str, Callable[[], Policy]], jobs: list[tuple], workers: int,
              parts: dict[str, str], video_dirs: dict[str, str | None],
              progress: Callable[[str, dict[str, Any]], None] | None, worker_timeout_s: float) -> None:
    # 'spawn': MuJoCo/EGL contexts and torch threads do not survive fork safely.
    ctx = mp.get_context("spawn")
    jq, rq = ctx.Queue(), ctx.Queue()
    for job in jobs:                 # ordered by task, so each worker rebuilds its env rarely
        jq.put(job)
    procs: dict[int, Any] = {}
    inflight: dict[int, tuple] = {}
    by_key = {_job_key(j): j for j in jobs}
    next_id = 0
    threads = max(1, (os.cpu_count() or 1) // workers)

    def spawn() -> None:
        nonlocal next_id
        p = ctx.Process(target=_worker, args=(next_id, factories, jq, rq, parts, video_dirs, threads),
                        daemon=True)
        p.start()
        procs[next_id] = p
        next_id += 1

    for _ in range(workers):
        spawn()
    remaining = len(jobs)
    last_msg = time.monotonic()
    try:
        while remaining > 0:
            try:
                kind, wid, payload = rq.get(timeout=2.0)
            except queue.Empty:
                kind = None
            # Only when the queue is drained, so a dead worker's last messages were all handled.
            for dead, p in ([(w, p) for w, p in procs.items() if not p.is_alive()] if kind is None else []):
                # A worker died (segfault in the simulator): record its episode, replace it.
                del procs[dead]
                key = inflight.pop(dead, None)
                if key is not None:
                    name, task, i, proto, _ = by_key[key]
                    rec = {"suite": task.suite, "task_id": task.task_id, "task": task.name,
                           "init_index": int(i), "seed": int(proto.seed), "success": False, "steps": 0,
                           "seconds": 0.0, "failure_reason": f"worker died (exit code {p.exitcode})"}
                    _write_records(_part_path(Path(parts[name]), rec), [rec])
                    remaining -= 1
                    if progress:
                        progress(name, rec)
                if remaining > len(inflight):
                    spawn()
            if kind is None:
                if time.monotonic() - last_msg > worker_timeout_s:
                    raise TimeoutError(f"no evaluation result for {worker_timeout_s:.0f} s; workers hung")
                continue
            last_msg = time.monotonic()
            if kind == "start":
                inflight[wid] = payload
            elif kind == "done":
                inflight.pop(wid, None)
                remaining -= 1
                if progress:
                    progress(*payload)
            else:  # an error outside the episode (e.g. writing the record): fatal, with the worker's traceback
                raise RuntimeError(f"evaluation worker {wid} failed:\n{payload}")
    finally:
        for _ in procs:
            jq.put(None)
        for p in procs.values():
            p.join(timeout=30)
            if p.is_alive():
                p.terminate()


def summarize(records: list[dict[str, Any]], protocol: dict | None = None) -> dict[str, Any]:
    """Success rate per task and per suite with Wilson 95% intervals, plus simulator versions."""
    from lada.sim.libero import sim_versions

    def block(rs: list[dict[str, Any]]) -> dict[str, Any]:
        n, k = len(rs), sum(bool(r["success"]) for r in rs)
        lo, hi = wilson_interval(k, n)
        return {"episodes": n, "successes": k, "success_rate": k / n if n else 0.0, "ci95": [lo, hi]}

    per_task: dict[str, Any] = {}
    per_suite: dict[str, Any] = {}
    for suite in sorted({r["suite"] for r in records}):
        srs = [r for r in records if r["suite"] == suite]
        per_suite[suite] = block(srs)
        for tid in sorted({r["task_id"] for r in srs}):
            trs = [r for r in srs if r["task_id"] == tid]
            per_task[f"{suite}/{tid}"] = {"task": trs[0]["task"], **block(trs)}
    reasons: dict[str, int] = {}
    for r in records:
        if not r["success"]:
            key = r["failure_reason"].split(":")[0]
            reasons[key] = reasons.get(key, 0) + 1
    return {"overall": block(records), "per_suite": per_suite, "per_task": per_task,
            "failure_reasons": reasons, "protocol": protocol or {}, "sim_versions": sim_versions()}
