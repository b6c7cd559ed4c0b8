"""``lada repro``'s engine: the stale stages of ``dvc.yaml`` run as ``dvc repro`` runs them, several
at a time, each recorded by ``dvc commit`` as soon as it ends.

``dvc repro`` runs one stage at a time, and two ``dvc repro`` processes in one workspace collide on
DVC's lock. The default profile's stages each use one core (params ``*.threads: 1``,
``*.workers: 1``): on the 2-core machine one training with two threads ran only 1.39-1.42x the
samples/s of one thread (``benchmarks/train.py --threads 1,2``), so two one-thread stages side by
side do more work per minute than one two-thread stage, and one stage's start-up (interpreter,
torch, MLflow: ~10-25 s) overlaps the other's work. Results do not depend on which stages share the
machine: each stage's thread and worker counts are its params, and evaluation outcomes are fixed
per episode.

Each stage is run as DVC runs it (``dvc/stage/run.py``): its non-persistent outs removed, then each
``cmd`` in turn through the shell, in the stage's ``wdir``. A stage starts once every stage it
depends on has been committed. Among the ready stages the one heading the longest chain of
expected work starts first (critical-path list scheduling): each stage's expected seconds are its
duration in the last run that ran it, kept in ``reports/stage_times.json`` (:data:`TIMES_FILE`,
committed with the reports, so a clean clone schedules by the committed run's times); a stage
with no record counts as the median of its group (``finetune@*``), else of all. Counting stages
instead of seconds had started the 25-minute LIBERO fine-tunes after every short fine-tune, and
CLIP-RT*'s 20-minute generalization evaluation, which only ``tables`` follows, last: the run's
final 20 minutes were that one stage. ``dvc commit -f <stage>`` then hashes its deps and outs
into ``dvc.lock`` and the cache, one DVC process at a time, while the next stage already runs on
the freed cores; an interrupted run resumes where ``dvc status`` says it stopped. After a failure
no new stage starts; the running ones finish and are committed.

What this engine does not do that ``dvc repro`` does: restore outputs from DVC's run-cache (a stage
whose exact inputs ran before is run again), and frozen stages (``dvc.yaml`` has none).
"""

from __future__ import annotations

import json
import os
import queue
import statistics
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

from lada.fileio import atomic_write_json
from pipeline.dvcfile import (Stage, downstream_closure, load_stages, prune_lock, remove_outs, run_dvc, stale_stages, tool_env,
                              topological, upstream)


TIMES_FILE = "reports/stage_times.json"     # {"seconds": {stage: s}}: the last run of each stage


@dataclass
class Outcome:
    """What one :func:`run` did. ``seconds``: wall time of each stage that ran, commit included."""

    ran: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)     # stage -> why
    not_started: list[str] = field(default_factory=list)     # left after a failure
    seconds: dict[str, float] = field(default_factory=dict)


def default_jobs() -> int:
    """The cores this process may use (its CPU affinity, which containers and ``taskset`` set)."""
    return max(1, len(_available_cores()) or os.cpu_count() or 1)


def with_upstream(stages: Mapping[str, Stage], targets: list[str]) -> list[str]:
    """``targets`` and every stage they depend on, as ``dvc repro <targets>`` would consider them."""
    unknown = [t for t in targets if t not in stages]
    if unknown:
        raise KeyError(f"dvc.yaml has no stage(s) {unknown}; it defines {sorted(stages)}")
    seen: set[str] = set()
    todo = list(targets)
    while todo:
        n = todo.pop()
        if n not in seen:
            seen.add(n)
            todo.extend(upstream(stages, n))
    return [n for n in stages if n in seen]


def plan(root: Path, targets: list[str] | None = None, force: bool = False
         ) -> tuple[dict[str, Stage], list[str]]:
    """The stages of ``<root>/dvc.yaml`` and, in dependency order, those to run: the ones ``dvc
    status`` reports changed and everything downstream of them (all of them with ``force``)."""
    stages = load_stages(root / "dvc.yaml")
    names = topological(stages, with_upstream(stages, targets) if targets else list(stages))
    todo = set(names) if force else downstream_closure(stages, names, stale_stages(root, names))
    return stages, [n for n in names if n in todo]


def load_times(path: Path) -> dict[str, float]:
    """Stage -> seconds of its last run, from :data:`TIMES_FILE`; {} when there is none. A file
    that cannot be read is an error naming it (a hand-edited file should not silently reorder)."""
    path = Path(path)
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
        return {str(k): float(v) for k, v in data["seconds"].items()}
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"{path}: not a stage-times file ({{\"seconds\": {{stage: seconds}}}}): {e}") from None


def save_times(path: Path, seconds: Mapping[str, float]) -> None:
    """Merge ``seconds`` into :data:`TIMES_FILE` (the stages that ran replace their old records)."""
    path = Path(path)
    merged = {**load_times(path), **{k: round(float(v), 1) for k, v in seconds.items()}}
    atomic_write_json(path, {"about": "seconds of each stage's commands in the last `lada repro` that ran it; "
                             "the scheduler's priorities (pipeline/scheduler.py)",
                             "seconds": dict(sorted(merged.items()))}, indent=1, sort_keys=False)


def expected_seconds(names: list[str], known: Mapping[str, float]) -> dict[str, float]:
    """Each stage's recorded seconds; else the median of its group's (the part before '@'); else
    the longest record, so a stage of a new kind starts early rather than last (at 1e9ef89 the
    median of all records ranked the new 655-s ``eval_twin@lada`` low, and it ran alone at the end
    of the run); else 1 (no records at all: the critical path then counts stages)."""
    groups: dict[str, list[float]] = {}
    for k, v in known.items():
        groups.setdefault(k.split("@")[0], []).append(v)
    fallback = max(known.values()) if known else 1.0
    return {n: known[n] if n in known else statistics.median(groups[n.split("@")[0]])
            if n.split("@")[0] in groups else fallback for n in names}


def critical_path(stages: Mapping[str, Stage], names: list[str], cost: Mapping[str, float]) -> dict[str, float]:
    """For each of ``names``: its own cost plus the costliest chain of ``names`` downstream of it
    (the scheduling priority: the longest remaining path to the end of the run)."""
    ups = {n: upstream(stages, n) & set(names) for n in names}
    below: dict[str, float] = {n: 0.0 for n in names}
    crit: dict[str, float] = {}
    for n in reversed(topological(dict(stages), names)):     # a stage's children come before it
        crit[n] = cost[n] + below[n]
        for u in ups[n]:
            below[u] = max(below[u], crit[n])
    return crit


def slots(jobs: int, cores: list[int] | None = None) -> list[set[int] | None]:
    """The CPU cores of each of ``jobs`` slots: the available cores split evenly, so two stages never
    share a core (an evaluation's renderer and torch size their thread pools to the cores they
    may use, lada.sim.pool); None (no pinning) when there are more slots than cores."""
    cores = sorted(cores if cores is not None else _available_cores())
    k = len(cores) // jobs
    if k < 1:
        return [None] * jobs
    return [set(cores[i * k:(i + 1) * k]) for i in range(jobs)]


def _available_cores() -> list[int]:
    try:
        return sorted(os.sched_getaffinity(0))
    except AttributeError:                          # not Linux: no pinning
        return []


def run_stage(root: Path, st: Stage, env: Mapping[str, str], echo: Callable[[str], None],
              cores: set[int] | None = None) -> None:
    """Run one stage's commands (non-persistent outs removed first); every line it prints goes to
    ``echo`` as ``[stage] line``. ``cores``: the CPU cores its processes may use (Linux affinity is
    per thread and inherited at fork, so it is set on the calling thread just before the command
    starts). RuntimeError names the stage, the command and its exit code."""
    remove_outs(root / st.wdir, [o.path for o in st.outs if not o.persist])
    if cores is not None:
        os.sched_setaffinity(0, cores)
    for cmd in st.cmds:
        with subprocess.Popen(cmd, shell=True, cwd=root / st.wdir, env=dict(env), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, bufsize=1, errors="replace") as proc:
            assert proc.stdout is not None
            for line in proc.stdout:
                echo(f"[{st.name}] {line.rstrip()}")
            code = proc.wait()
        if code != 0:
            raise RuntimeError(f"stage {st.name}: `{cmd}` exited {code}")


def run(root: Path, stages: Mapping[str, Stage], todo: list[str], jobs: int,
        env: Mapping[str, str] | None = None, echo: Callable[[str], None] = print,
        times: Path | None = None) -> Outcome:
    """Run the stages ``todo`` (each of whose upstream stages is either in ``todo`` or up to date),
    at most ``jobs`` at once, each committed to DVC when it ends; returns what happened.
    ``times``: the stage-times file that orders them (:data:`TIMES_FILE`); each stage that runs
    records its seconds there as it ends."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    root = Path(root)
    full_env = {**tool_env(), "PYTHONUNBUFFERED": "1", **(env or {})}
    planned = set(todo)
    needs = {n: upstream(stages, n) & planned for n in todo}
    rank = critical_path(stages, todo, expected_seconds(todo, load_times(times) if times else {}))
    order = {n: i for i, n in enumerate(todo)}
    pending = sorted(todo, key=lambda n: (-rank[n], order[n]))
    out = Outcome()
    done: set[str] = set()
    dvc_lock = threading.Lock()                    # one DVC process at a time (its repo lock)
    print_lock = threading.Lock()
    events: queue.Queue[tuple[str, str, object]] = queue.Queue()   # (freed | done | failed, stage, detail)

    def say(line: str) -> None:
        with print_lock:
            echo(line)

    free = list(slots(jobs))
    everything = set(_available_cores()) or None

    def one(name: str, cores: set[int] | None) -> None:
        t0 = time.monotonic()
        say(f"Running stage '{name}'" + (f" on core(s) {sorted(cores)}:" if cores else ":"))
        try:
            try:
                run_stage(root, stages[name], full_env, say, cores)
            finally:
                if cores is not None and everything is not None:
                    os.sched_setaffinity(0, everything)   # this thread's DVC commit may use any core
                events.put(("freed", name, cores))     # the next stage may start on these cores now
            ran_s = time.monotonic() - t0
            with dvc_lock:
                run_dvc(root, "commit", "-f", name)
                if times is not None:
                    save_times(times, {name: ran_s})
            seconds = time.monotonic() - t0
            say(f"stage '{name}' done and committed in {seconds:.0f} s")
            events.put(("done", name, seconds))
        except Exception as e:                      # noqa: BLE001 -- reported, the others finish
            events.put(("failed", name, str(e)))

    running: set[str] = set()                      # started and not yet committed (or failed)
    # up to ``jobs`` stages run commands; as many more threads may be committing the ones before
    with ThreadPoolExecutor(max_workers=2 * jobs, thread_name_prefix="stage") as pool:
        while pending or running:
            if not out.failed:
                for name in [n for n in pending if needs[n] <= done]:
                    if not free:
                        break
                    pending.remove(name)
                    running.add(name)
                    pool.submit(one, name, free.pop())
            if not running:
                break
            kind, name, detail = events.get()
            if kind == "freed":
                free.append(detail)                    # type: ignore[arg-type]
            elif kind == "done":
                running.discard(name)
                out.seconds[name] = float(detail)      # type: ignore[arg-type]
                out.ran.append(name)
                done.add(name)
            else:
                running.discard(name)
                out.failed[name] = str(detail)
                say(f"stage '{name}' failed: {detail}")
    out.not_started = [n for n in todo if n in pending]
    return out


def repro(root: Path, targets: list[str] | None = None, force: bool = False, jobs: int | None = None,
          echo: Callable[[str], None] = print) -> Outcome:
    """Plan and run under one MLflow parent run named ``repro`` (the stage processes inherit its
    id), then drop the lock entries of stages ``dvc.yaml`` no longer defines, as
    :func:`pipeline.dvcfile.repro_under_parent` does. RuntimeError, naming the failed stages and
    those not started, if any failed (the stages that ran are committed all the same)."""
    from pipeline import tracking
    jobs = jobs or default_jobs()
    stages, todo = plan(root, targets, force)
    echo(f"{len(todo)} stage(s) to run, {jobs} at a time" if todo else "Data and pipelines are up to date.")
    tags = {"flow": "repro", "targets": ",".join(targets or []), "jobs": str(jobs)}
    with tracking.parent_run("repro", tags, root=root):
        out = run(root, stages, todo, jobs, echo=echo, times=root / TIMES_FILE)
        if out.failed:
            raise RuntimeError(f"stages failed: {sorted(out.failed)}; not started: {out.not_started}; "
                               f"committed: {out.ran}\n" + "\n".join(f"{k}: {v}" for k, v in out.failed.items()))
    prune_lock(root, set(stages))
    return out
