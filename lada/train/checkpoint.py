"""Self-describing training checkpoints, written atomically and read with ``weights_only=True``.

A checkpoint is one dict of tensors and plain types:

    format        "lada-checkpoint/1"
    kind          "pretrain" | "finetune"
    config        the run's full config (``cfg.to_dict()``)
    primitive_spec  PrimitiveSpec.to_dict()
    action_stats  normalisation of the action head (fine-tuning) or None
    code_version  {"lada": lada.__version__, "git_commit": str | None}
    step          optimizer steps taken
    model         state_dict of the LadaModel
    objective     state_dict of the objective's own parameters (CLIP-RT* logit bias)
    optimizer, scheduler   their state_dicts
    rng           torch / numpy / python generator states
    sampler       the data cursor (see lada.train.data)
    extra         anything else the loop must restore (adaptive-weight history)
    history       every row the run logged, [{"step", "metrics"}] (a resumed curve replays them)
    inputs        :func:`inputs_fingerprint`: what the weights depend on besides the config
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import subprocess
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from lada.hashing import file_sha256
from lada.train.config import diff_keys

FORMAT = "lada-checkpoint/1"
# keys that may change between a run and its resumption without changing the trained weights
# (num_workers is not one: an iterable dataset's order depends on its worker count; the decode
# cache is: cached and decoded images are the same; so is the CPU thread count)
RESUME_IGNORED = ("eval_batches", "eval_every", "decode_cache_mb", "threads")


def code_version() -> dict[str, Any]:
    """lada.__version__ and the git commit of the source tree, when it is a git checkout."""
    import lada
    commit = None
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(lada.__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5)
        if out.returncode == 0:
            commit = out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {"lada": lada.__version__, "git_commit": commit}


def rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": [s for s in torch.cuda.get_rng_state_all()] if torch.cuda.is_available() else [],
        "numpy": [np_state[0], torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
                  int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "python": _to_lists(random.getstate()),
    }


def _to_lists(x: Any) -> Any:
    return [_to_lists(v) for v in x] if isinstance(x, (tuple, list)) else x


def _to_tuples(x: Any) -> Any:
    return tuple(_to_tuples(v) for v in x) if isinstance(x, list) else x


def set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state["cuda"]))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    random.setstate(_to_tuples(state["python"]))


def save(path: str | Path, payload: Mapping[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically (tmp file in the same folder, then os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        torch.save(dict(payload, format=FORMAT), tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


class CheckpointError(ValueError):
    """A file that is not a readable LaDA checkpoint. The message is one line naming the file, so
    a command that loads one reports it without a traceback (``pipeline.cli``)."""


class CheckpointNotFound(CheckpointError, FileNotFoundError):
    """No file at the checkpoint's path."""


def load(path: str | Path, map_location: str | torch.device = "cpu", mmap: bool = False) -> dict[str, Any]:
    """Read one of our checkpoints (``weights_only=True``: tensors and plain types only); any file
    that is not one raises :class:`CheckpointError`. ``mmap``: map the file instead of reading it,
    so a caller that wants the config and metadata only does not read the weights (a fine-tuned
    checkpoint is ~110 MB; the evaluator asks several questions of it before any episode)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointNotFound(f"checkpoint not found: {path}")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as e:  # noqa: BLE001 - re-raised with the file named
        # torch's own message is a page long (weights_only advice); its type says enough
        raise CheckpointError(f"cannot read checkpoint {path}: not a torch.save file of tensors and plain "
                              f"types ({type(e).__name__} in torch.load)") from e
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a LaDA checkpoint (format "
                              f"{ck.get('format') if isinstance(ck, dict) else type(ck).__name__!r}, "
                              f"expected {FORMAT!r})")
    for key in ("kind", "config", "model", "step"):
        if key not in ck:
            raise CheckpointError(f"checkpoint {path} lacks the key {key!r}")
    return ck


def check_config(ck: Mapping[str, Any], requested: Mapping[str, Any], path: str | Path, kind: str) -> None:
    """Refuse to resume from a checkpoint of another kind or another config, naming the keys."""
    if ck["kind"] != kind:
        raise ValueError(f"checkpoint {path} is a {ck['kind']} checkpoint, cannot resume {kind} from it")
    keys = diff_keys(ck["config"], requested, ignore=RESUME_IGNORED)
    if keys:
        raise ValueError(f"checkpoint {path} was written with a different config; differing keys: {', '.join(keys)}")


def inputs_fingerprint(sources: Mapping[str, str | os.PathLike[str]] | None = None,
                       pretrained: str | os.PathLike[str] | None = None) -> dict[str, str]:
    """What a run's weights depend on besides its config: the ``lada`` package's sources, the bytes
    of every file under each data source, and the checkpoint it starts from. ``resume="auto"``
    continues a checkpoint only when this is unchanged, so a run whose data or code changed under a
    persisted output folder (``dvc.yaml`` ``persist: true``) starts over instead of mixing the two."""
    import lada
    root = Path(lada.__file__).resolve().parent
    code = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        code.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    out = {"lada_sources": code.hexdigest()[:16]}
    for name, folder in sorted((sources or {}).items()):
        d = Path(folder)
        if not d.is_dir():
            raise FileNotFoundError(f"data source {name!r}: no folder {d}")
        # the label stage already hashed its parts (label_manifest.json): reuse those digests rather
        # than re-read every Parquet byte at each start (terabytes at paper scale)
        manifest = d / "label_manifest.json"
        known = ({q["file"]: q["sha256"] for q in json.loads(manifest.read_text()).get("parts", []) if "sha256" in q}
                 if manifest.is_file() else {})
        h = hashlib.sha256()
        for f in sorted(x for x in d.rglob("*") if x.is_file()):
            rel = f.relative_to(d).as_posix()
            h.update(rel.encode() + b"\0" + (known.get(rel) or file_sha256(f)).encode() + b"\0")
        out[f"data/{name}"] = h.hexdigest()[:16]
    if pretrained:
        out["pretrained"] = file_sha256(pretrained)[:16]
    return out


def why_not_resume(ck: Mapping[str, Any], requested: Mapping[str, Any], inputs: Mapping[str, str],
                   kind: str) -> str | None:
    """``None`` when ``ck`` can be continued by a run of ``kind`` with this config and these inputs,
    else the reason in words (for ``resume="auto"``, which then starts over)."""
    if ck.get("kind") != kind:
        return f"it is a {ck.get('kind')} checkpoint, this is a {kind} run"
    keys = diff_keys(ck["config"], requested, ignore=RESUME_IGNORED)
    if keys:
        return f"it was written with a different config (differing keys: {', '.join(keys)})"
    have = dict(ck.get("inputs") or {})
    changed = sorted(k for k in set(have) | set(inputs) if have.get(k) != inputs.get(k))
    if changed:
        return f"its inputs changed since ({', '.join(changed)})"
    return None


def last_path(out_dir: str | Path) -> Path:
    return Path(out_dir) / "checkpoints" / "last.pt"


def periodic_path(out_dir: str | Path, step: int) -> Path:
    return Path(out_dir) / "checkpoints" / f"step_{step:07d}.pt"
