"""The stages of ``dvc.yaml`` as DVC itself resolves them (``foreach``/``matrix`` expanded,
``${...}`` interpolated, ``vars`` loaded), and the few ``dvc`` invocations the flows and ``lada repro``
make (``status``, ``repro``, ``commit``).

Only what the flows need: each stage's name (``stage@item``), commands, wdir, deps, outs (with
``persist``) and metrics, and the DAG between stages (a stage depends on another when one of its
deps is, or lies inside, one of the other's outs).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

import yaml

from lada.fileio import atomic_write


@dataclass(frozen=True)
class Out:
    path: str
    persist: bool = False


@dataclass(frozen=True)
class Stage:
    name: str
    cmds: list[str]
    wdir: str
    deps: list[str]
    outs: list[Out]           # outs + metrics + plots that are files the stage writes
    metrics: list[str]


def _from_dvc(stage: Any, root: Path) -> Stage:
    """Our view of one of DVC's ``PipelineStage`` objects (paths as dvc.yaml writes them)."""
    from dvc.dependency.param import ParamsDependency
    cmd = stage.cmd
    return Stage(stage.name, [cmd] if isinstance(cmd, str) else [str(c) for c in cmd],
                 Path(os.path.relpath(stage.wdir, root)).as_posix(),
                 [str(d.def_path) for d in stage.deps if not isinstance(d, ParamsDependency)],
                 [Out(str(o.def_path), bool(o.persist)) for o in stage.outs],
                 [str(o.def_path) for o in stage.outs if o.metric])


def _dvc_stages(root: Path, dvcfile: Path, where: Path, config: dict[str, Any] | None = None) -> dict[str, Stage]:
    from dvc.exceptions import DvcException
    from dvc.repo import Repo
    try:
        with Repo(str(root), config=config) as repo:
            return {s.name: _from_dvc(s, dvcfile.parent) for s in repo.stage.load_file(str(dvcfile))}
    except DvcException as e:
        raise ValueError(f"DVC cannot resolve {where}: {e}") from e


def _vars_files(doc: Mapping[str, Any]) -> Iterator[Path]:
    """The files that dvc.yaml's ``vars`` (top-level and per stage) load, relative to its folder."""
    def files(entries: Any, wdir: str = ".") -> Iterator[Path]:
        for v in entries or []:
            if isinstance(v, str):                 # "file.yaml" or "file.yaml:key1,key2"
                yield Path(wdir, v.partition(":")[0])
    yield from files(doc.get("vars"))
    for body in (doc.get("stages") or {}).values():
        for d in (body, body.get("do") or {}):
            yield from files(d.get("vars"), str(d.get("wdir") or body.get("wdir") or "."))


def load_stages(path: str | Path, params: Mapping[str, Any] | None = None) -> dict[str, Stage]:
    """All stages of the dvc.yaml at ``path`` keyed by their DVC names, read from DVC's own index.

    ``params``: the values the stage definitions are resolved with. None (or exactly the contents
    of the project's params.yaml, DVC's default interpolation context): the project's stages as
    ``dvc repro`` sees them. Other values (params.yaml merged with an overlay such as
    params/paper.yaml, see :func:`pipeline.params.load_params`): an overlay can change the stage
    set itself (``variants``, ``mimicgen_variants``, ``finetune_runs``), and DVC resolves dvc.yaml
    only against the params.yaml on disk, so DVC resolves a scratch copy of dvc.yaml (with the files
    its ``vars`` load and the project's .dvc/config) beside a params.yaml holding ``params``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no dvc.yaml at {path}")
    root = path.parent
    on_disk = root / "params.yaml"
    if params is None or (on_disk.is_file() and dict(params) == (yaml.safe_load(on_disk.read_text()) or {})):
        return _dvc_stages(root, path, path)
    doc = yaml.safe_load(path.read_text()) or {}
    with tempfile.TemporaryDirectory(prefix="lada-stages-") as tmp:
        scratch = Path(tmp)
        (scratch / ".dvc").mkdir()
        if (root / ".dvc" / "config").is_file():      # parsing options (parsing.bool, parsing.list)
            shutil.copy(root / ".dvc" / "config", scratch / ".dvc" / "config")
        for rel in _vars_files(doc):
            if ".." in rel.parts or rel.is_absolute():
                raise ValueError(f"{path}: vars file {rel} lies outside the project; cannot resolve it with an overlay")
            if rel.as_posix() != "params.yaml" and (root / rel).is_file():
                (scratch / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy(root / rel, scratch / rel)
        shutil.copy(path, scratch / "dvc.yaml")
        (scratch / "params.yaml").write_text(yaml.safe_dump(dict(params), sort_keys=False))
        return _dvc_stages(scratch, scratch / "dvc.yaml", path, {"core": {"no_scm": True}})


def _norm(p: str, wdir: str) -> str:
    return str(Path(wdir, p)).rstrip("/")


def upstream(stages: Mapping[str, Stage], name: str) -> set[str]:
    """Direct upstream stages of ``name``: those with an out equal to, inside, or a folder containing,
    one of its deps (``label`` depends on the folder ``data/frames`` that holds each ``ingest``'s out),
    as DVC's own graph has them."""
    st = stages[name]
    deps = [_norm(d, st.wdir) for d in st.deps]
    ups = set()
    for other, s in stages.items():
        if other == name:
            continue
        for o in s.outs:
            op = _norm(o.path, s.wdir)
            if any(d == op or d.startswith(op + "/") or op.startswith(d + "/") for d in deps):
                ups.add(other)
                break
    return ups


def topological(stages: dict[str, Stage], names: list[str]) -> list[str]:
    """``names`` ordered so that every stage comes after its upstream stages among them."""
    chosen, order, seen = set(names), [], set()

    def visit(n: str) -> None:
        if n in seen:
            return
        seen.add(n)
        for u in sorted(upstream(stages, n)):
            if u in chosen:
                visit(u)
        order.append(n)

    for n in names:
        visit(n)
    return order


def downstream_closure(stages: dict[str, Stage], names: list[str], roots: set[str]) -> set[str]:
    """``roots`` plus every stage in ``names`` downstream of one of them."""
    out = set(roots)
    for n in topological(stages, names):
        if upstream(stages, n) & out:
            out.add(n)
    return out


# ---------------------------------------------------------------- running dvc

def remove_outs(base: Path, paths: list[str]) -> None:
    """Remove a stage's non-persistent outs (``paths``, relative to its wdir ``base``) before it
    runs, as ``dvc repro`` does."""
    for out in paths:
        p = Path(base, out)
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


def tail(text: str, n: int = 3000) -> str:
    return text[-n:] if len(text) > n else text


def tool_env() -> dict[str, str]:
    """The environment with this interpreter's bin folder first on PATH: a served flow run may start
    without the venv activated, and stage commands (`lada ...`, `python ...`) must be the venv's."""
    bin_dir = str(Path(sys.executable).parent)
    return {**os.environ, "PATH": os.pathsep.join([bin_dir, os.environ.get("PATH", "")])}


def run_dvc(root: Path, *args: str, timeout: float | None = None) -> subprocess.CompletedProcess[str]:
    env = tool_env()
    exe = shutil.which("dvc", path=env["PATH"]) or "dvc"
    proc = subprocess.run([exe, *args], cwd=root, env=env, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"`dvc {' '.join(args)}` failed in {root} (exit {proc.returncode}):\n"
                           f"{tail(proc.stdout)}\n{tail(proc.stderr)}")
    return proc


def stale_stages(root: Path, names: list[str]) -> set[str]:
    """Names among ``names`` that ``dvc status`` reports changed (one dvc process)."""
    if not names:
        return set()
    out = run_dvc(root, "status", "--json", *names).stdout.strip()
    return set(json.loads(out or "{}"))


def prune_lock(root: Path, names: set[str]) -> list[str]:
    """Drop the ``dvc.lock`` entries of stages that ``dvc.yaml`` no longer defines and return their
    names. DVC rewrites the entry of each stage it runs and never removes one, so a removed
    foreach item or a renamed stage would stay in the lock (and in ``dvc metrics``/``plots``
    diffs) for good. A round trip through ruamel, as DVC writes the file, leaves the kept entries
    byte for byte."""
    from ruamel.yaml import YAML
    path = root / "dvc.lock"
    if not path.is_file():
        return []
    yaml_rt = YAML()
    data = yaml_rt.load(path.read_text())
    stale = [k for k in (data.get("stages") or {}) if k not in names]
    if stale:
        for k in stale:
            del data["stages"][k]
        buf = io.StringIO()
        yaml_rt.dump(data, buf)
        atomic_write(path, buf.getvalue())
    return stale


def repro_under_parent(root: Path, targets: list[str] | None = None, force: bool = False,
                       capture: bool = True) -> str:
    """``dvc repro [--force] [targets]`` under one MLflow parent run named ``repro``: the stage
    processes DVC starts inherit ``LADA_PARENT_RUN_ID`` and link their runs to it. After a
    successful repro, lock entries of stages no longer in ``dvc.yaml`` are pruned."""
    from pipeline import tracking
    args = ["repro", *(["--force"] if force else []), *(targets or [])]
    with tracking.parent_run("repro", {"flow": "repro", "targets": ",".join(targets or [])}, root=root):
        if capture:
            out = run_dvc(root, *args).stdout
        else:
            env = tool_env()
            rc = subprocess.run([shutil.which("dvc", path=env["PATH"]) or "dvc", *args], cwd=root, env=env).returncode
            if rc != 0:
                raise RuntimeError(f"`dvc {' '.join(args)}` failed in {root} (exit {rc})")
            out = ""
    prune_lock(root, set(load_stages(root / "dvc.yaml")))   # the names DVC sees: params.yaml, no overlay
    return out
