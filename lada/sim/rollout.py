"""The parallel, resumable evaluator: W worker processes, E envs per process, one record per episode.

Every finished episode is written at once as its own small Parquet part file
(``<out>.parts/<suite>__<task_id>__<init>__<seed>.parquet``, tmp + ``os.replace``), so a killed run
loses at most the episodes in flight; a rerun skips every recorded episode, and at the end all
records are merged (de-duplicated on the episode key) into ``out_parquet``, again atomically.
:func:`evaluate_all` runs several policies (checkpoints) through one pool.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import json
import math
import multiprocessing as mp
import os
import queue
import random
import signal
import sys
import threading
import time
import traceback
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable, Generator

import numpy as np

from lada.hashing import file_sha256
from lada.sim.base import EvalProtocol, Policy, TaskSpec
from lada.stats import wilson_interval  # noqa: F401  (re-exported: lada.sim.rollout.wilson_interval)

RECORD_COLUMNS = ["suite", "task_id", "task", "init_index", "seed", "success", "steps", "seconds",
                  "failure_reason", "config"]
KEY = ("suite", "task_id", "init_index", "seed", "config")




def _qualname(obj: Any) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', type(obj).__qualname__)}"


def policy_identity(factory: Callable[[], Any]) -> str:
    """What names the policy a factory builds, for the resume key.

    ``factory.identity()`` when it has one (``lada.policy.PolicyFactory``: the checkpoint's sha256);
    a ``functools.partial`` names its function and arguments, an argument that is an existing file
    by its sha256 (``partial(load_policy, "model.pt")``); anything else by its class only."""
    ident = getattr(factory, "identity", None)
    if callable(ident):
        return str(ident())
    if isinstance(factory, functools.partial):
        parts = [_qualname(factory.func)]
        for k, v in [(None, a) for a in factory.args] + sorted(factory.keywords.items()):
            if isinstance(v, (str, os.PathLike)) and Path(v).is_file():
                v = f"sha256:{file_sha256(v)}"
            parts.append(f"{k}={v!r}" if k else repr(v))
        return "|".join(parts)
    return _qualname(type(factory))


def episode_config(policy_id: str, task: TaskSpec, proto: EvalProtocol) -> str:
    """Hash of everything that defines an episode besides its (init, seed): policy, task, protocol."""
    extra = {k: v for k, v in sorted(task.extra.items()) if isinstance(v, (str, int, float, bool))}
    blob = json.dumps({"policy": policy_id, "task": [task.suite, task.task_id, task.name, task.instruction, extra],
                       "protocol": asdict(proto)}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class ConstantPolicy:
    """Returns the same chunk of K actions at every query: the evaluator's cost floor (benchmarks, tests)."""

    def __init__(self, action: tuple[float, ...] = (0, 0, 0, 0, 0, 0, -1), k: int = 8) -> None:
        self.chunk = np.tile(np.asarray(action, dtype=np.float64).reshape(1, 7), (k, 1))

    def predict(self, image: np.ndarray, instruction: str) -> np.ndarray:
        return self.chunk

    def predict_batch(self, images: np.ndarray, instructions: list[str]) -> np.ndarray:
        return np.broadcast_to(self.chunk, (len(instructions),) + self.chunk.shape)

    def reset(self) -> None:
        """Stateless."""

    def identity(self) -> str:
        return f"ConstantPolicy:{hashlib.sha256(self.chunk.tobytes()).hexdigest()[:16]}"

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


def _check_chunk(out: Any) -> np.ndarray:
    chunk = np.asarray(out, dtype=np.float64)
    if chunk.ndim == 1:
        chunk = chunk[None]
    if chunk.ndim != 2 or chunk.shape[1] != 7 or chunk.shape[0] == 0:
        raise ValueError(f"policy returned actions of shape {chunk.shape}, expected (K, 7)")
    if not np.all(np.isfinite(chunk)):
        raise ValueError("policy returned non-finite actions")
    return chunk


def _record(task: TaskSpec, init_index: int, proto: EvalProtocol, success: bool, steps: int, seconds: float,
            reason: str, config: str = "") -> dict[str, Any]:
    return {"suite": task.suite, "task_id": task.task_id, "task": task.name, "init_index": int(init_index),
            "seed": int(proto.seed), "success": bool(success), "steps": int(steps), "seconds": float(seconds),
            "failure_reason": "" if success else reason, "config": config}


def episode(env: Any, policy: Any, task: TaskSpec, init_index: int, proto: EvalProtocol,
            frames: list[np.ndarray] | None = None) -> Generator[np.ndarray, Any, dict[str, Any]]:
    """One episode as a generator: yields each query's image, is sent the policy's answer (a (K, 7)
    chunk, or the exception the query raised), returns the record (``StopIteration.value``).

    Resets the policy (``policy.reset()``, where it has one) and seeds the RNGs at the start. Policy
    exceptions become the record's ``failure_reason``; env exceptions propagate."""
    _seed_everything(proto.seed)
    t0 = time.perf_counter()
    steps, success, reason = 0, False, ""
    reset = getattr(policy, "reset", None)
    if callable(reset):
        try:
            reset()
        except Exception as e:
            reason = f"policy error: reset: {type(e).__name__}: {e}"
    env.reset(init_index)
    wait = np.asarray(proto.wait_action, dtype=np.float64)
    for _ in range(proto.num_wait_steps):
        env.step(wait)
    while not reason and steps < proto.max_steps and not success:
        image = env.render()[proto.camera]
        if frames is not None:
            frames.append(image)
        out = yield image
        try:
            if isinstance(out, BaseException):
                raise out
            chunk = _check_chunk(out)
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
    return _record(task, init_index, proto, success, steps, time.perf_counter() - t0, reason)


def _query(policy: Any, image: np.ndarray, instruction: str) -> Any:
    try:
        return policy.predict(image, instruction)
    except Exception as e:
        return e


def run_episode(env: Any, policy: Policy, task: TaskSpec, init_index: int, proto: EvalProtocol,
                frames: list[np.ndarray] | None = None) -> dict[str, Any]:
    """One episode: reset (env and policy), wait steps, then query-render-execute K actions
    open-loop until done.

    Renders only at query steps (once per chunk). Policy exceptions become the record's
    ``failure_reason``; env exceptions propagate (the caller retries them once).
    """
    gen = episode(env, policy, task, init_index, proto, frames)
    try:
        image = next(gen)
        while True:
            image = gen.send(_query(policy, image, task.instruction))
    except StopIteration as stop:
        return stop.value


def _part_path(parts: Path, rec: dict[str, Any]) -> Path:
    return parts / f"{rec['suite']}__{rec['task_id']}__{rec['init_index']}__{rec['seed']}__{rec['config']}.parquet"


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
                      ("steps", pa.int32()), ("seconds", pa.float64()), ("failure_reason", pa.string()),
                      ("config", pa.string())])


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
            r["config"] = r.get("config") or ""       # records written before the key had a config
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
               proto.multisample, proto.meshes)
        if key != self.key:
            self.drop()
            self.env = make_env(task, image_size=proto.image_size, camera=proto.camera, wrist=proto.wrist,
                                reflections=proto.reflections, multisample=proto.multisample,
                                meshes=proto.meshes)
            self.key = key
        return self.env

    def drop(self) -> None:
        if self.env is not None:
            try:
                self.env.close()
            except Exception:
                pass
        self.env, self.key = None, None


_LOCAL_CACHES = [_EnvCache()]       # in-process evaluation (workers=0) keeps its envs between calls
_LOCAL_CACHE = _LOCAL_CACHES[0]


def _local_caches(n: int) -> list[_EnvCache]:
    while len(_LOCAL_CACHES) < n:
        _LOCAL_CACHES.append(_EnvCache())
    return _LOCAL_CACHES[:n]


class _Policies:
    """The policies of one process, each built on first use from its request's factory (a worker
    of a batched evaluation may serve several checkpoints). Env slot 0, and every slot of a policy
    with ``predict_batch`` (whose rows are independent episodes), share one instance; a policy
    without it gets one instance per slot, so per-episode state never crosses episodes."""

    def __init__(self, factories: dict[str, Callable[[], Policy]]) -> None:
        self.factories = factories
        self.built: dict[tuple[str, int], tuple[Policy | None, str]] = {}

    def get(self, name: str, slot: int = 0) -> tuple[Policy | None, str]:
        if (name, 0) not in self.built:
            self.built[(name, 0)] = _build_policy(self.factories[name])
        shared = self.built[(name, 0)]
        if slot == 0 or shared[0] is None or hasattr(shared[0], "predict_batch"):
            return shared
        if (name, slot) not in self.built:
            self.built[(name, slot)] = _build_policy(self.factories[name])
        return self.built[(name, slot)]


def _build_policy(policy_factory: Callable[[], Policy]) -> tuple[Policy | None, str]:
    try:
        return policy_factory(), ""
    except Exception as e:
        return None, f"policy factory error: {type(e).__name__}: {e}"


class _Slot:
    """One env slot's current episode."""

    def __init__(self, index: int, job: tuple, policy: Any) -> None:
        self.index, self.job, self.policy = index, job, policy
        self.gen: Generator[np.ndarray, Any, dict[str, Any]] | None = None
        self.image: np.ndarray | None = None
        self.frames: list[np.ndarray] | None = None
        self.attempt = 0


_NO_JOB_NOW = object()


class _Runner:
    """Runs jobs on E env slots in lockstep: every round each live slot renders its query frame,
    the round's queries go to the policies (one ``predict_batch`` per policy where it has one and
    more than one slot asks, else one ``predict`` each), then each slot executes its chunk. A slot
    whose episode ends takes the next job. E = 1: one ``predict`` per query, as one env a worker."""

    def __init__(self, factories: dict[str, Callable[[], Policy]], caches: list[_EnvCache],
                 parts: dict[str, str], video_dirs: dict[str, str | None],
                 on_start: Callable[[tuple], None] | None = None,
                 on_done: Callable[[tuple, dict[str, Any]], None] | None = None) -> None:
        self.policies, self.caches = _Policies(factories), caches
        self.parts, self.video_dirs = parts, video_dirs
        self.on_start, self.on_done = on_start, on_done

    def run(self, next_job: Callable[[bool], Any]) -> None:
        """``next_job(block)`` -> a job, None (no more jobs, ever) or ``_NO_JOB_NOW`` (only when
        not blocking: none queued now)."""
        slots: list[_Slot | None] = [None] * len(self.caches)
        exhausted = False
        while True:
            for s in range(len(slots)):
                while slots[s] is None and not exhausted:
                    job = next_job(all(x is None for x in slots))
                    if job is _NO_JOB_NOW:
                        break
                    if job is None:
                        exhausted = True
                        break
                    slots[s] = self._open(s, job)
            live = [x for x in slots if x is not None]
            if not live:
                return
            for slot, answer in zip(live, self._answer(live)):
                if self._advance(slot, answer):
                    slots[slot.index] = None

    def _open(self, s: int, job: tuple) -> _Slot | None:
        if self.on_start:
            self.on_start(job)
        name, task, init_index, proto = job[:4]
        policy, perr = self.policies.get(name, s)
        if policy is None:
            self._finish(job, _record(task, init_index, proto, False, 0, 0.0, perr), None)
            return None
        slot = _Slot(s, job, policy)
        return None if self._advance(slot, None) else slot

    def _advance(self, slot: _Slot, answer: Any) -> bool:
        """Start the slot's episode (no generator yet) or send it the policy's answer; True when
        the episode is over (its record written). An env failure restarts the episode once on a
        fresh env."""
        name, task, init_index, proto, want_video = slot.job[:5]
        cache = self.caches[slot.index]
        while True:
            try:
                if slot.gen is None:
                    slot.frames = [] if want_video else None
                    slot.gen = episode(cache.get(task, proto), slot.policy, task, init_index, proto, slot.frames)
                    slot.image = next(slot.gen)
                else:
                    slot.image = slot.gen.send(answer)
                return False
            except StopIteration as stop:
                self._finish(slot.job, stop.value, slot.frames)
                return True
            except Exception as e:
                slot.attempt += 1
                slot.gen = None
                cache.drop()
                if slot.attempt >= 2:
                    reason = f"env error (attempt {slot.attempt}): {type(e).__name__}: {e}"
                    self._finish(slot.job, _record(task, init_index, proto, False, 0, 0.0, reason), None)
                    return True

    def _answer(self, live: list[_Slot]) -> list[Any]:
        answers: list[Any] = [None] * len(live)
        groups: dict[tuple, list[int]] = {}
        for k, slot in enumerate(live):
            groups.setdefault((id(slot.policy), slot.image.shape), []).append(k)
        for rows in groups.values():
            policy = live[rows[0]].policy
            instructions = [live[k].job[1].instruction for k in rows]
            batch = None
            if len(rows) > 1 and hasattr(policy, "predict_batch"):
                try:
                    batch = np.asarray(policy.predict_batch(np.stack([live[k].image for k in rows]), instructions))
                    if batch.ndim != 3 or batch.shape[0] != len(rows):
                        raise ValueError(f"predict_batch returned shape {batch.shape} for {len(rows)} queries")
                except Exception:
                    batch = None         # ask each row on its own: a bad row fails only its episode
            for j, k in enumerate(rows):
                answers[k] = batch[j] if batch is not None else _query(policy, live[k].image, instructions[j])
        return answers

    def _finish(self, job: tuple, rec: dict[str, Any], frames: list[np.ndarray] | None) -> None:
        name, task, init_index = job[0], job[1], job[2]
        rec["config"] = job[5]
        video_dir = self.video_dirs.get(name)
        if frames and video_dir:
            _save_video(Path(video_dir), task, init_index, frames, rec["success"])
        _write_records(_part_path(Path(self.parts[name]), rec), [rec])
        if self.on_done:
            self.on_done(job, rec)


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


PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int | None, poll_s: float = 1.0) -> None:
    """Make this worker die with the evaluator that started it, even under ``kill -9``.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` (the kernel kills us when the parent exits).
    Everywhere, as a fallback: a daemon thread that exits the process once the parent pid changes
    (re-parented to init or a subreaper); also checked at once, for a parent that died before the
    prctl."""
    if parent_pid is None:
        return
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except Exception:
            pass
    if os.getppid() != parent_pid:
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="lada-eval-parent-watchdog", daemon=True).start()


def _worker(wid: int, factories: dict[str, Callable[[], Policy]], jobs: Any, results: Any,
            parts: dict[str, str], video_dirs: dict[str, str | None], threads: int = 1,
            envs_per_worker: int = 1, parent_pid: int | None = None) -> None:
    _die_with_parent(parent_pid)
    os.environ.setdefault("MUJOCO_GL", "egl")
    _split_threads(threads)
    caches = [_EnvCache() for _ in range(envs_per_worker)]

    def next_job(block: bool) -> Any:
        if block:
            return jobs.get()
        try:
            return jobs.get_nowait()
        except queue.Empty:
            return _NO_JOB_NOW

    runner = _Runner(factories, caches, parts, video_dirs,
                     on_start=lambda job: results.put(("start", wid, _job_key(job))),
                     on_done=lambda job, rec: results.put(("done", wid, (job[0], rec, _job_key(job)))))
    try:
        runner.run(next_job)
    except Exception:  # an error outside the episode (e.g. writing the record): fatal, reported
        results.put(("error", wid, traceback.format_exc()))
    finally:
        for c in caches:
            c.drop()


def _job_key(job: tuple) -> tuple:
    name, task, init_index, proto = job[:4]
    return (name, task.suite, task.task_id, init_index, proto.seed)


@dataclass(frozen=True)
class EvalRequest:
    """One policy on its tasks: the unit that :func:`evaluate_all` batches into one worker pool.

    ``policy_factory``: picklable zero-argument callable building the policy in a worker.
    ``inits``: init indices per task (default all). Records go to ``out_parquet`` (resumable).
    ``policy_id``: the policy's identity in the resume key (default :func:`policy_identity` of the
    factory: a checkpoint file's sha256)."""

    name: str
    policy_factory: Callable[[], Policy]
    tasks: list[TaskSpec]
    out_parquet: str | Path
    inits: list[int] | None = None
    video_dir: str | Path | None = None
    policy_id: str | None = None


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
        _Runner(factories, _local_caches(min(envs_per_worker, len(jobs))), parts, vdirs,
                on_done=on_done).run(lambda block: next(pending, None))
    elif jobs:
        # processes first, then envs: 4 jobs, 2 workers, E = 4 -> 2 workers x 2 envs
        n_workers = min(workers, len(jobs))
        _run_pool(factories, jobs, n_workers, parts, vdirs, progress, worker_timeout_s,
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
    _write_records(out, all_records)          # merge parts into the one file, then drop the parts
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
              progress: Callable[[str, dict[str, Any]], None] | None, worker_timeout_s: float,
              envs_per_worker: int = 1) -> None:
    # 'spawn': MuJoCo/EGL contexts and torch threads do not survive fork safely.
    ctx = mp.get_context("spawn")
    jq, rq = ctx.Queue(), ctx.Queue()
    for job in jobs:                 # ordered by task, so each worker rebuilds its env rarely
        jq.put(job)
    procs: dict[int, Any] = {}
    inflight: dict[int, set[tuple]] = {}
    by_key = {_job_key(j): j for j in jobs}
    next_id = 0
    threads = max(1, (os.cpu_count() or 1) // workers)

    def spawn() -> None:
        nonlocal next_id
        p = ctx.Process(target=_worker, args=(next_id, factories, jq, rq, parts, video_dirs, threads,
                                              envs_per_worker, os.getpid()), daemon=True)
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
                # A worker died (segfault in the simulator): record its episodes, replace it.
                del procs[dead]
                for key in sorted(inflight.pop(dead, set())):
                    name, task, i, proto, _, config = by_key[key]
                    rec = _record(task, i, proto, False, 0, 0.0, f"worker died (exit code {p.exitcode})", config)
                    _write_records(_part_path(Path(parts[name]), rec), [rec])
                    remaining -= 1
                    if progress:
                        progress(name, rec)
                if remaining > sum(len(v) for v in inflight.values()):
                    spawn()
            if kind is None:
                if time.monotonic() - last_msg > worker_timeout_s:
                    raise TimeoutError(f"no evaluation result for {worker_timeout_s:.0f} s; workers hung")
                continue
            last_msg = time.monotonic()
            if kind == "start":
                inflight.setdefault(wid, set()).add(payload)
            elif kind == "done":
                name, rec, key = payload
                inflight.get(wid, set()).discard(key)
                remaining -= 1
                if progress:
                    progress(name, rec)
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
    # Every episode's outcome under its pairing key: variants rolled out on the same (task, init
    # state) episodes are compared episode by episode (lada.report.paired_difference).
    episodes = {episode_key(r): int(bool(r["success"])) for r in sorted(records, key=episode_key)}
    return {"overall": block(records), "per_suite": per_suite, "per_task": per_task,
            "failure_reasons": reasons, "episodes": episodes, "protocol": protocol or {},
            "sim_versions": sim_versions()}


def episode_key(rec: dict[str, Any]) -> str:
    """``<suite>/<task_id>/<init_index>``: what makes two variants' episodes the same episode."""
    return f"{rec['suite']}/{int(rec['task_id'])}/{int(rec['init_index'])}"
