"""The evaluator's workers: W spawned processes, each stepping E envs in lockstep and batching their
policy queries (Runner); workers die with their parent (parent-death signal and a watchdog)."""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import queue
import signal
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Generator

import numpy as np

from lada.sim.base import EvalProtocol, Policy, TaskSpec
from lada.sim.episode import RENDER_FIELDS, episode, make_record, protocol_env, query_policy
from lada.sim.records import part_path, save_video, write_records


class _EnvCache:
    """One env per process, rebuilt only when the task changes (env construction costs seconds)."""

    def __init__(self) -> None:
        self.key: tuple | None = None
        self.env: Any = None

    def get(self, task: TaskSpec, proto: EvalProtocol) -> Any:
        key = (task.suite, task.task_id, *(getattr(proto, k) for k in RENDER_FIELDS))
        if key != self.key:
            self.drop()
            self.env = protocol_env(task, proto)
            self.key = key
        # Visual perturbations (lada.sim.perturb) are set on every episode's env, so an env kept from
        # a perturbed evaluation renders unperturbed in the next one; the env applies them at reset.
        perturb = getattr(proto, "perturb", ())
        setter = getattr(self.env, "set_perturbation", None)
        if setter is not None:
            setter(perturb, proto.seed)
        elif perturb:
            raise ValueError(f"{task.suite}: its env has no set_perturbation (visual perturbations need a robosuite scene)")
        return self.env

    def drop(self) -> None:
        if self.env is not None:
            try:
                self.env.close()
            except Exception:
                pass
        self.env, self.key = None, None


LOCAL_CACHES = [_EnvCache()]       # in-process evaluation (workers=0) keeps its envs between calls
LOCAL_CACHE = LOCAL_CACHES[0]


def local_caches(n: int) -> list[_EnvCache]:
    while len(LOCAL_CACHES) < n:
        LOCAL_CACHES.append(_EnvCache())
    return LOCAL_CACHES[:n]


class _Policies:
    """The policies of one process, each built on first use from its request's factory (a worker
    of a batched evaluation may serve several checkpoints). Env slot 0, and every slot of a policy
    with ``predict_batch`` (whose rows are independent episodes), share one instance; every other
    slot gets an instance of its own, so per-episode state never crosses episodes: a ``fork()`` of
    slot 0's instance where the policy has one (ClipRtPolicy: a sibling sharing the model, whose
    queries ``Runner`` batches through ``predict_siblings``), else one built by the factory."""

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
            fork = getattr(shared[0], "fork", None)
            self.built[(name, slot)] = _build_policy(fork if callable(fork) else self.factories[name])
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
        self.extras: dict[str, np.ndarray] = {}     # the query's other inputs (lada.sim.episode.episode)
        self.frames: list[np.ndarray] | None = None
        self.attempt = 0


_NO_JOB_NOW = object()
# a query's extra inputs (predict keywords) -> the predict_batch keywords that take them stacked
_BATCH_KEYWORDS = {"wrist_image": "wrist_images", "state": "states"}


class Runner:
    """Runs jobs on E env slots in lockstep: every round each live slot renders its query frame,
    the round's queries go to the policies (where more than one slot asks: one ``predict_batch``
    per policy that has one, one ``predict_siblings`` per family of forks that has it, else one
    ``predict`` each), then each slot executes its chunk. A slot whose episode ends takes the next
    job. E = 1: one ``predict`` per query, as one env a worker."""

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
            self._finish(job, make_record(task, init_index, proto, False, 0, 0.0, perr), None)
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
                    slot.image, slot.extras = next(slot.gen)
                else:
                    slot.image, slot.extras = slot.gen.send(answer)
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
                    self._finish(slot.job, make_record(task, init_index, proto, False, 0, 0.0, reason), None)
                    return True

    def _answer(self, live: list[_Slot]) -> list[Any]:
        """The round's answers, one per live slot: a (K, 7) chunk, or the exception its query raised.

        Rows are grouped by policy and image shape: a shared instance's rows by its id, the rows of
        a forked policy's siblings (one instance per slot, ``predict_siblings``) by the ``family``
        object they share, and by the shapes of the extra inputs (wrist frame, state) the policy
        reads. A group of more than one row is asked in one call, ``predict_batch(images
        (B, H, W, 3), instructions)`` (with ``wrist_images=`` (B, H, W, 3) and ``states=`` (B, D)
        where the rows carry them) or ``predict_siblings(policies, images, instructions)`` (the same
        keywords), each
        -> (B, K, 7); if that call raises or returns another shape, each row is asked on its own, so
        a bad row fails only its episode."""
        answers: list[Any] = [None] * len(live)
        groups: dict[tuple, list[int]] = {}
        for k, slot in enumerate(live):
            family = getattr(slot.policy, "family", None) if hasattr(slot.policy, "predict_siblings") else None
            key = ("siblings", id(family)) if family is not None else ("policy", id(slot.policy))
            extra = tuple((n, np.shape(v)) for n, v in sorted(slot.extras.items()))
            groups.setdefault(key + (slot.image.shape, extra), []).append(k)
        for rows in groups.values():
            policy = live[rows[0]].policy
            instructions = [live[k].job[1].instruction for k in rows]
            batch = None
            if len(rows) > 1 and (hasattr(policy, "predict_batch") or hasattr(policy, "predict_siblings")):
                images = np.stack([live[k].image for k in rows])
                extras = {_BATCH_KEYWORDS[n]: np.stack([live[k].extras[n] for k in rows]) for n in live[rows[0]].extras}
                try:
                    if hasattr(policy, "predict_batch"):
                        batch = np.asarray(policy.predict_batch(images, instructions, **extras))
                    else:
                        batch = np.asarray(policy.predict_siblings([live[k].policy for k in rows], images,
                                                                   instructions, **extras))
                    if batch.ndim != 3 or batch.shape[0] != len(rows):
                        raise ValueError(f"batched query returned shape {batch.shape} for {len(rows)} queries")
                except Exception:
                    batch = None         # ask each row on its own: a bad row fails only its episode
            for j, k in enumerate(rows):
                answers[k] = batch[j] if batch is not None else query_policy(live[k].policy, live[k].image,
                                                                             instructions[j], live[k].extras)
        return answers

    def _finish(self, job: tuple, rec: dict[str, Any], frames: list[np.ndarray] | None) -> None:
        name, task, init_index = job[0], job[1], job[2]
        rec["config"] = job[5]
        video_dir = self.video_dirs.get(name)
        if frames and video_dir:
            save_video(Path(video_dir), task, init_index, frames, rec["success"])
        write_records(part_path(Path(self.parts[name]), rec), [rec])
        if self.on_done:
            self.on_done(job, rec)


def available_cores() -> int:
    """The cores this process may use: its CPU affinity (``taskset``, a container's cpuset, or
    ``lada repro`` running two stages side by side, one core each), else the machine's count."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:                          # not Linux
        return max(1, os.cpu_count() or 1)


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

    runner = Runner(factories, caches, parts, video_dirs,
                     on_start=lambda job: results.put(("start", wid, job_key(job))),
                     on_done=lambda job, rec: results.put(("done", wid, (job[0], rec, job_key(job)))))
    try:
        runner.run(next_job)
    except Exception:  # an error outside the episode (e.g. writing the record): fatal, reported
        results.put(("error", wid, traceback.format_exc()))
    finally:
        for c in caches:
            c.drop()


def job_key(job: tuple) -> tuple:
    name, task, init_index, proto = job[:4]
    return (name, task.suite, task.task_id, init_index, proto.seed)


def run_pool(factories: dict[str, Callable[[], Policy]], jobs: list[tuple], workers: int,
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
    by_key = {job_key(j): j for j in jobs}
    next_id = 0
    threads = max(1, available_cores() // workers)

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
                    rec = make_record(task, i, proto, False, 0, 0.0, f"worker died (exit code {p.exitcode})", config)
                    write_records(part_path(Path(parts[name]), rec), [rec])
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
