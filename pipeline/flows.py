"""Prefect flows: ``ablations`` (variants × benchmarks fanned out over a process pool) and ``repro``.

Both run the *same* stage commands as DVC: the ``cmd`` of each stage is read from ``dvc.yaml`` as
DVC's own index resolves it (:func:`pipeline.dvcfile.load_stages`; under an overlay, resolved with
the overlay's params), run as a subprocess in the stage's ``wdir``, in dependency order. A command is split into an argument list
(``shlex``) and run without a shell, so no params value (a variant or benchmark name from a
Prefect-supplied overlay) can add a shell command; a stage of several commands lists them in
``cmd``. Variant and benchmark names are checked against the known ones before anything runs. Afterwards one ``dvc commit -f`` records the
stages that ran, so a later ``dvc repro`` does not redo them. DVC is never run concurrently: parallel
``dvc repro`` processes in one workspace collide on DVC's lock, so the fan-out happens in Prefect
(``ProcessPoolTaskRunner`` here; :mod:`pipeline.cluster` runs the same flow body on a Dask
cluster through ``prefect_dask.DaskTaskRunner``, since tasks only run shell commands on a
shared workspace).

One flow run = one MLflow parent run; the stage processes inherit its id (``LADA_PARENT_RUN_ID``).
"""

from __future__ import annotations

import collections
import json
import logging
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable

from prefect import flow, get_run_logger, task
from prefect.exceptions import MissingContextError
from prefect.futures import wait
from prefect.task_runners import ProcessPoolTaskRunner

from lada.variants import VARIANT_NAMES, parse_run
from pipeline.dvcfile import (Stage, downstream_closure, load_stages, remove_outs, repro_under_parent, run_dvc, stale_stages, tail,
                              tool_env, topological, upstream)
from pipeline.params import load_params

DEFAULT_VARIANTS = list(VARIANT_NAMES)          # the registry's (lada.variants)
DEFAULT_BENCHMARKS = ["libero", "mimicgen"]
SEEDED_BENCHMARK = "libero"      # eval_libero runs every entry of params runs: the seed replicas too
EVAL_RETRIES = 2                 # a crashed eval shard is retried; the evaluator resumes from its saved shards


_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


def check_names(variants: list[str], benchmarks: list[str], params: dict[str, Any]) -> None:
    """Every variant is one of the four of the study, every benchmark a key of params
    ``finetune.benchmarks`` (else one of the defaults) and a plain name; ``ValueError`` otherwise."""
    bad = [v for v in variants if v not in VARIANT_NAMES]
    if bad:
        raise ValueError(f"unknown variant(s) {bad}; known: {list(VARIANT_NAMES)}")
    known = sorted(((params.get("finetune") or {}).get("benchmarks") or {})) or DEFAULT_BENCHMARKS
    bad = [b for b in benchmarks if b not in known or not _NAME.match(str(b))]
    if bad:
        raise ValueError(f"unknown benchmark(s) {bad}; known: {known}")


def stage_names(variants: list[str], benchmarks: list[str], params: dict[str, Any] | None = None,
                runs: list[str] | None = None) -> list[str]:
    """The stages an ablation sweep runs, named as ``dvc.yaml``'s foreach expands them: for each
    variant ``pretrain@v``, and for each benchmark that evaluates it ``finetune@v-b`` and ``eval_b@v``.
    A benchmark evaluates the variants of params ``<benchmark>_variants`` where that key exists
    (the default profile: ``mimicgen_variants``), else every variant. LIBERO (Table 1) evaluates
    each variant's seed replicas too: the runs of params ``runs`` of a chosen variant
    (``lada-s1``: ``pretrain@lada-s1 -> finetune@lada-s1-libero -> eval_libero@lada-s1``); ``runs``
    gives that list where ``params`` is not given (variants asked for by name)."""
    params = params or {}
    listed = params.get("runs") if runs is None else runs
    replicas = [r for r in listed or [] if r not in variants and parse_run(r)[0] in variants]
    names = [f"pretrain@{v}" for v in [*variants, *replicas]]
    pairs = [(v, b) for b in benchmarks for v in variants if v in (params.get(f"{b}_variants") or variants)]
    pairs += [(r, b) for b in benchmarks if b == SEEDED_BENCHMARK for r in replicas]
    names += [f"finetune@{v}-{b}" for v, b in pairs]
    names += [f"eval_{b}@{v}" for v, b in pairs]
    return names


def _run_cmd(name: str, cmds: list[str], cwd: str, env: dict[str, str], clear: list[str]) -> str:
    """Run one stage's commands like ``dvc repro`` would: clear its non-persistent outs (first
    attempt only, so a retried eval resumes from the shards it saved), then each cmd, split into
    an argument list and run without a shell (see the module docstring)."""
    from prefect.runtime import task_run
    if task_run.run_count <= 1:
        remove_outs(Path(cwd), clear)
    try:
        logger = get_run_logger()
    except MissingContextError:                # called outside a flow run (tests, scripts)
        logger = logging.getLogger("pipeline.flows")
    # unbuffered children: their lines reach the Prefect UI as they are printed
    full_env = {**tool_env(), "PYTHONUNBUFFERED": "1", **env}
    logs = []
    for cmd in cmds:
        args = shlex.split(cmd)
        if args:
            args[0] = shutil.which(args[0], path=full_env.get("PATH")) or args[0]
        code, out = stream_command(args, cwd, full_env, lambda line: logger.info("%s | %s", name, line))
        logs.append(out)
        if code != 0:
            raise RuntimeError(f"stage {name}: `{cmd}` exited {code} (attempt {task_run.run_count}):\n{tail(out)}")
    return tail("".join(logs), 2000)


def stream_command(args: list[str], cwd: str, env: dict[str, str], on_line: Callable[[str], None],
                   keep: int = 400) -> tuple[int, str]:
    """Run ``args`` (no shell) and hand every line it prints (stdout and stderr merged, in order)
    to ``on_line`` as it arrives, not when the process ends; returns (exit code, its last ``keep`` lines)."""
    last: collections.deque[str] = collections.deque(maxlen=keep)
    with subprocess.Popen(args, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, bufsize=1, errors="replace") as proc:
        assert proc.stdout is not None
        for line in proc.stdout:
            line = line.rstrip("\n")
            last.append(line)
            on_line(line)
        code = proc.wait()
    return code, "\n".join(last) + ("\n" if last else "")


@task(name="stage", task_run_name="{name}")
def run_stage(name: str, cmds: list[str], cwd: str, env: dict[str, str], clear: list[str]) -> str:
    return _run_cmd(name, cmds, cwd, env, clear)


@task(name="eval-stage", task_run_name="{name}", retries=EVAL_RETRIES, retry_delay_seconds=2)
def run_eval_stage(name: str, cmds: list[str], cwd: str, env: dict[str, str], clear: list[str]) -> str:
    return _run_cmd(name, cmds, cwd, env, clear)


def _submit_plan(stages: dict[str, Stage], plan: list[str], root: Path, env: dict[str, str]) -> dict[str, Any]:
    """Submit every stage of ``plan`` (topologically ordered) with ``wait_for`` its upstream futures."""
    futures: dict[str, Any] = {}
    planned = set(plan)
    for name in plan:
        st = stages[name]
        deps = [futures[u] for u in upstream(stages, name) if u in planned]
        runner = run_eval_stage if name.startswith("eval") else run_stage
        futures[name] = runner.submit(name, st.cmds, str(root / st.wdir), env,
                                      [o.path for o in st.outs if not o.persist], wait_for=deps)
    return futures


def _snapshot_metrics(root: Path, stages: dict[str, Stage], names: list[str], seed: int) -> None:
    """Keep an extra seed's metrics files (``reports/seeds/<seed>/<path>``) before the next seed overwrites them."""
    for n in names:
        for m in stages[n].metrics:
            src = root / stages[n].wdir / m
            if src.exists():
                dst = root / "reports" / "seeds" / str(seed) / m
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, dst)


@flow(name="ablations", task_runner=ProcessPoolTaskRunner(), log_prints=True)
def ablations(variants: list[str] | None = None, benchmarks: list[str] | None = None,
              seeds: list[int] | None = None, params_file: str | None = None,
              project_dir: str = ".", force: bool = False, track: bool = True) -> dict[str, list[str]]:
    """Run ``pretrain@v → finetune@v-b → eval_b@v`` for every variant × benchmark, in parallel where
    the DAG allows, then ``dvc commit`` them.

    variants / benchmarks: default ``params.yaml``'s ``variants`` / ``benchmarks`` (else all four
    variants and both benchmarks); with the default variants a benchmark runs only those of params
    ``<benchmark>_variants`` where given (as ``dvc.yaml`` does), with named variants every pair
    must be a stage of ``dvc.yaml``. The seeds that Tables 1 and 3 pool are the DAG's own replicas
    (params ``runs``: ``<variant>-s<k>``, committed like any stage); seeds: further, exploratory
    seeds of the whole plan, run first with ``LADA_SEED=<seed>`` (recorded in MLflow and copied to
    ``reports/seeds/<seed>/``, never committed nor read by the tables); the params seed runs last
    and is the one DVC records. params_file: an overlay (e.g. ``params/paper.yaml``) passed to the stages
    as ``LADA_PARAMS_OVERLAY``; its results are not ``dvc commit``-ed (dvc.lock records params.yaml). force: run stages even if ``dvc status`` says they are up to date.
    Returns ``{"ran": [...], "skipped": [...], "committed": [...]}``.
    """
    logger = get_run_logger()
    root = Path(project_dir).resolve()
    params = load_params(root / "params.yaml", overlay=params_file)
    asked = variants
    variants = list(variants or params.get("variants") or DEFAULT_VARIANTS)
    benchmarks = list(benchmarks or params.get("benchmarks") or DEFAULT_BENCHMARKS)
    check_names(variants, benchmarks, params)
    stages = load_stages(root / "dvc.yaml", params)
    # variants asked for by name run on every benchmark asked for; the default sweep is the DAG's own
    # (and, on LIBERO, their seed replicas of params runs: Tables 1 and 3 pool a variant's seeds)
    names = stage_names(variants, benchmarks, None if asked else params, runs=params.get("runs"))
    missing = [n for n in names if n not in stages]
    if missing:
        raise KeyError(f"{root / 'dvc.yaml'} has no stage(s) {missing} (params finetune_runs and "
                       f"<benchmark>_variants list what the DAG runs); it defines {sorted(stages)}")
    plan = topological(stages, names)
    outside = sorted(set().union(*(upstream(stages, n) for n in plan)) - set(plan))
    env: dict[str, str] = {"LADA_ROOT": str(root)}
    if params_file:
        env["LADA_PARAMS_OVERLAY"] = params_file

    parent = None
    if track:
        from pipeline import tracking
        from prefect.runtime import flow_run
        parent = tracking.start_parent(f"ablations@{flow_run.name or 'local'}",
                                       {"flow": "ablations", "variants": ",".join(variants),
                                        "benchmarks": ",".join(benchmarks)}, root=root)
        env[tracking.PARENT_ENV] = parent
    status = "FAILED"
    try:
        if outside:    # the shared inputs (demos, ingest, label): one sequential dvc process
            logger.info("dvc repro %s", " ".join(outside))
            run_dvc(root, "repro", *outside)
        extra_seeds = [s for s in (seeds or []) if s != params.get("seed")]
        for seed in extra_seeds:
            logger.info("seed %s: running %d stages", seed, len(plan))
            futs = _submit_plan(stages, plan, root, {**env, "LADA_SEED": str(seed)})
            for f in futs.values():
                f.result()
            _snapshot_metrics(root, stages, plan, seed)
        todo = set(plan) if force or extra_seeds else downstream_closure(stages, plan, stale_stages(root, plan))
        run_plan = [n for n in plan if n in todo]
        logger.info("running %s; up to date: %s", run_plan, [n for n in plan if n not in todo])
        futs = _submit_plan(stages, run_plan, root, env)
        wait(list(futs.values()))
        done = [n for n in run_plan if futs[n].state.is_completed()]
        # Record what succeeded even if something else failed; one process (DVC's lock). Not under
        # an overlay: dvc.lock would pair these outputs with params.yaml's values, which they do not match.
        committed = done if done and not params_file else []
        if committed:
            run_dvc(root, "commit", "-f", *committed)
        failed = [n for n in run_plan if n not in done]
        if failed:
            raise RuntimeError(f"stages failed: {failed} (committed: {committed})")
        status = "FINISHED"
        return {"ran": run_plan, "skipped": [n for n in plan if n not in todo], "committed": committed}
    finally:
        if parent:
            from pipeline import tracking
            tracking.end_parent(parent, status, root=root)


@flow(name="repro", log_prints=True)
def repro(targets: list[str] | None = None, project_dir: str = ".", force: bool = False) -> str:
    """``dvc repro [targets]`` under one MLflow parent run (every stage run links to it)."""
    out = repro_under_parent(Path(project_dir).resolve(), targets, force)
    print(tail(out))
    return out


def _healthy(api_url: str, timeout: float = 2.0) -> bool:
    import urllib.request
    try:
        with urllib.request.urlopen(api_url.rstrip("/") + "/health", timeout=timeout) as r:
            return r.status == 200
    except OSError:
        return False


def _spawn(args: list[str], env: dict[str, str], log: Path, cwd: Path) -> subprocess.Popen[bytes]:
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as f:   # the child keeps its own copy of the descriptor
        return subprocess.Popen(args, cwd=cwd, env=env, stdout=f, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)


def launch(root: Path, port: int = 4200, wait_s: float = 90.0) -> dict[str, Any]:
    """Start a local Prefect server on 127.0.0.1 (unless ``$PREFECT_API_URL`` answers) and a
    process serving the deployments; write their PIDs to ``.prefect/lada-serve.json``; return that record.

    ``PREFECT_HOME`` defaults to ``<root>/.prefect`` so the server's database stays in the project.
    """
    import time
    env = {**os.environ, "PREFECT_HOME": os.environ.get("PREFECT_HOME", str(root / ".prefect")),
           "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1"}
    home = Path(env["PREFECT_HOME"])
    api = os.environ.get("PREFECT_API_URL") or f"http://127.0.0.1:{port}/api"
    record: dict[str, Any] = {"api_url": api, "server_pid": None, "serve_pid": None,
                              "logs": [str(home / "server.log"), str(home / "serve.log")]}
    if not _healthy(api):
        exe = shutil.which("prefect") or str(Path(sys.executable).parent / "prefect")
        api = f"http://127.0.0.1:{port}/api"
        server = _spawn([exe, "server", "start", "--host", "127.0.0.1", "--port", str(port), "--analytics-off"],
                        env, home / "server.log", root)
        record.update(api_url=api, server_pid=server.pid)
        deadline = time.monotonic() + wait_s
        while not _healthy(api):
            if server.poll() is not None or time.monotonic() > deadline:
                stop_pids([server.pid])
                raise RuntimeError(f"Prefect server did not come up on {api}; see {home / 'server.log'}")
            time.sleep(0.5)
    env["PREFECT_API_URL"] = api
    # every deployment, the cluster flows' too (pipeline.cluster imports this module, not back)
    record["serve_pid"] = _spawn([sys.executable, "-m", "pipeline.cluster", "serve"], env,
                                 home / "serve.log", root).pid
    (home / "lada-serve.json").write_text(json.dumps(record, indent=2) + "\n")
    return record


def stop_pids(pids: list[int], timeout: float = 15.0) -> list[int]:
    """SIGTERM each pid's process group (we started them as session leaders), SIGKILL what is left
    after ``timeout`` s (Prefect workers may ignore SIGTERM), then wait for it. Returns the pids
    that were running."""
    import signal
    import time
    alive = []
    for pid in pids:
        try:
            os.killpg(pid, signal.SIGTERM)
            alive.append(pid)
        except (ProcessLookupError, PermissionError):
            continue
    for sig_timeout, sig in ((timeout, None), (10.0, signal.SIGKILL)):
        deadline = time.monotonic() + sig_timeout
        for pid in alive:
            if sig is not None and _exists(pid):
                try:
                    os.killpg(pid, sig)
                except ProcessLookupError:
                    pass
            while _exists(pid) and time.monotonic() < deadline:
                time.sleep(0.2)
    return alive


def _exists(pid: int) -> bool:
    """Whether ``pid`` still runs; reaps it first if it is our own exited child."""
    try:
        if os.waitpid(pid, os.WNOHANG)[0] == pid:
            return False
    except ChildProcessError:
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:   # a zombie still answers kill(0); its state in /proc says it is gone
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except OSError:
        return True


def stop(root: Path) -> list[int]:
    """Stop what :func:`launch` started (serve process first), by the PIDs it recorded."""
    rec_path = Path(os.environ.get("PREFECT_HOME", str(root / ".prefect"))) / "lada-serve.json"
    if not rec_path.exists():
        return []
    rec = json.loads(rec_path.read_text())
    stopped = stop_pids([p for p in (rec.get("serve_pid"), rec.get("server_pid")) if p])
    rec_path.unlink()
    return stopped
