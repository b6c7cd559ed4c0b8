"""Parameters and provenance for a stage run: params.yaml (+ overlay), a stable hash, git state, DVC experiment.

Stages read their knobs through :func:`load_params` so that the values DVC tracks (``params.yaml``
keys listed per stage in ``dvc.yaml``) are exactly the values the code sees. A *profile*
(``params/paper.yaml``, ``params/smoke.yaml``) is an overlay: only what differs from
``params.yaml``, applied by :func:`apply_overlay` (rules there and in docs/profiles.md).
``lada repro --profile NAME`` hands it to DVC as ``dvc exp run --set-param`` overrides
(:func:`set_param_overrides`), so the params.yaml DVC records holds the profile's values.
``load_params`` also applies an overlay from its ``overlay`` argument or ``$LADA_PARAMS_OVERLAY``
(the ablation flow's ``params_file``). ``LADA_SEED`` overrides the top-level ``seed`` key: the
ablation flow uses it to run extra seeds without editing ``params.yaml``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

import yaml

PARAMS_FILE = "params.yaml"
OVERLAY_ENV = "LADA_PARAMS_OVERLAY"
SEED_ENV = "LADA_SEED"


def repo_root(start: str | os.PathLike[str] | None = None) -> Path:
    """The project root: ``LADA_ROOT`` if set, else the nearest folder above ``start`` (default the
    working directory) holding ``dvc.yaml``, ``params.yaml`` or ``.git``; else ``start`` itself."""
    env = os.environ.get("LADA_ROOT")
    if env:
        return Path(env).resolve()
    here = Path(start or os.getcwd()).resolve()
    for d in (here, *here.parents):
        if any((d / m).exists() for m in ("dvc.yaml", PARAMS_FILE, ".git")):
            return d
    return here


# ---------------------------------------------------------------- profiles (overlays)

PROFILES_DIR = "params"          # params/<name>.yaml: `lada repro --profile <name>`
PROFILE_ENV = "LADA_PROFILE"     # set by `lada repro --profile` for the stages: see git_info
ADD, DROP = "+", "~"             # overlay key prefixes, as in `dvc exp run -S +key=v` / `-S ~key`


class OverlayError(ValueError):
    """An overlay that does not fit params.yaml: a key it lacks (a typo unless written ``+key``),
    a ``+key`` it already has, a ``~key`` it lacks or given a value."""


def _marker(key: Any) -> tuple[str, Any]:
    if isinstance(key, str) and key[:1] in (ADD, DROP) and len(key) > 1:
        return key[0], key[1:]
    return "", key


def _no_markers(value: Any, path: str, where: str) -> None:
    """A subtree taken as is (new, or replacing a non-mapping) has nothing to merge into."""
    if isinstance(value, Mapping):
        for k, v in value.items():
            if _marker(k)[0]:
                raise OverlayError(f"{where}: {path}.{k}: '{k[0]}' marks a key of params.yaml to add or "
                                   f"remove, but {path} is not merged into params.yaml (it is new or replaces a value)")
            _no_markers(v, f"{path}.{k}", where)


def apply_overlay(base: Mapping[str, Any], overlay: Mapping[str, Any], where: str = "overlay",
                  _prefix: str = "") -> dict[str, Any]:
    """``base`` (params.yaml) with ``overlay`` (a profile) applied; neither is modified.

    * ``key: value`` overrides a key params.yaml has (else an error naming the key path: a typo
      guard). Mappings merge key by key; any other value (a list, a scalar, null) replaces.
    * ``+key: value`` adds a key params.yaml lacks (an error if it has it); the value is taken as is.
    * ``~key:`` (no value: null) removes a key params.yaml has (an error if it lacks it).

    ``null`` is a value like any other (``model.pretrained: null``); only ``~`` removes.
    """
    out = dict(base)
    seen: dict[Any, str] = {}
    for raw, value in overlay.items():
        mark, key = _marker(raw)
        path = f"{_prefix}{key}"
        if key in seen:
            raise OverlayError(f"{where}: {path} is given twice ({seen[key]!r} and {raw!r})")
        seen[key] = raw
        if mark == DROP:
            if key not in base:
                raise OverlayError(f"{where}: ~{path} removes a key params.yaml does not have")
            if value is not None:
                raise OverlayError(f"{where}: ~{path} removes the key and takes no value, got {value!r}")
            del out[key]
        elif mark == ADD:
            if key in base:
                raise OverlayError(f"{where}: +{path} adds a key params.yaml already has (override it as {key!r})")
            _no_markers(value, path, where)
            out[key] = value
        else:
            if key not in base:
                raise OverlayError(f"{where}: {path} is not a key of params.yaml (a typo? a key the profile "
                                   f"adds is written '+{key}')")
            if isinstance(value, Mapping) and isinstance(base[key], Mapping):
                out[key] = apply_overlay(base[key], value, where, f"{path}.")
            else:
                _no_markers(value, path, where)
                out[key] = value
    return out


def same(a: Any, b: Any) -> bool:
    """Equal as parsed YAML, types included (``1``, ``1.0`` and ``true`` differ), key order aside."""
    return json.dumps(a, sort_keys=True, default=repr) == json.dumps(b, sort_keys=True, default=repr)


def profile_path(profile: str | os.PathLike[str], root: str | os.PathLike[str] | None = None) -> Path:
    """``paper`` -> ``<root>/params/paper.yaml``; a path (``x/y.yaml``, absolute or from the root) as is.
    Unknown -> ValueError naming the profiles there are."""
    root = Path(root) if root is not None else repo_root()
    text = str(profile)
    if text.endswith((".yaml", ".yml")) or os.sep in text or "/" in text:
        p = Path(text)
        p = p if p.is_absolute() else root / p
        if not p.is_file():
            raise ValueError(f"profile file not found: {p}")
        return p
    p = root / PROFILES_DIR / f"{text}.yaml"
    if not p.is_file():
        known = sorted(q.stem for q in (root / PROFILES_DIR).glob("*.yaml"))
        raise ValueError(f"unknown profile {text!r}; known: {', '.join(known) or 'none'} "
                         f"({PROFILES_DIR}/<name>.yaml), or a path to an overlay file")
    return p


def load_profile(profile: str | os.PathLike[str], root: str | os.PathLike[str] | None = None,
                 base: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``params.yaml`` (or ``base``) with the profile's overlay applied: the params a
    ``lada repro --profile`` run records. No ``$LADA_SEED`` / ``$LADA_PARAMS_OVERLAY``."""
    root = Path(root) if root is not None else repo_root()
    p = profile_path(profile, root)
    return apply_overlay(base if base is not None else read_yaml(root / PARAMS_FILE), read_yaml(p), relative_to_root(p, root))


def relative_to_root(p: Path, root: Path) -> str:
    """``p`` as a path inside ``root`` (``params/paper.yaml``), else as given."""
    try:
        return str(p.resolve().relative_to(Path(root).resolve()))
    except ValueError:
        return str(p)


# `dvc exp run --set-param` takes Hydra override patterns: keys must be identifiers (no spaces),
# strings are quoted; an override the grammar cannot say is an error, never a silent change.
_HYDRA_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_\-]*")


def _hydra_key(key: Any, path: str) -> str:
    if not isinstance(key, str) or not _HYDRA_KEY.fullmatch(key):
        raise OverlayError(f"{path}: the key {key!r} cannot be written in a `dvc exp run --set-param` "
                           f"override (keys must match {_HYDRA_KEY.pattern}); change it in params.yaml instead")
    return key


def _hydra_value(v: Any, path: str) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v != v or v in (float("inf"), float("-inf")):
            raise OverlayError(f"{path}: {v!r} is not a value a profile may set")
        r = repr(v)
        if "e" in r and "." not in r.split("e")[0]:          # Hydra reads 1e-05 as a string, 1.0e-05 as a float
            m, e = r.split("e")
            r = f"{m}.0e{e}"
        return r
    if isinstance(v, str):
        if "\\" in v or "${" in v:
            raise OverlayError(f"{path}: the string {v!r} holds a backslash or '${{': "
                               "a `--set-param` override would not keep it as written")
        return "'" + v.replace("'", "\\'") + "'"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_hydra_value(x, f"{path}[{i}]") for i, x in enumerate(v)) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_hydra_key(k, path)}: {_hydra_value(x, f'{path}.{k}')}" for k, x in v.items()) + "}"
    raise OverlayError(f"{path}: a {type(v).__name__} is not a params value")


def set_param_overrides(current: Mapping[str, Any], target: Mapping[str, Any], _prefix: str = "") -> list[str]:
    """The ``dvc exp run --set-param`` overrides (Hydra patterns) that turn ``current`` into
    ``target``: ``~key`` removes, ``+key=v`` adds, ``key=v`` changes a value (a mapping replaced
    by a non-mapping, or the reverse: ``~key`` then ``+key=v``). Mappings are compared key by key,
    lists as a whole. Only the keys an override names must be Hydra identifiers."""
    out: list[str] = []

    def key(k: Any) -> str:
        return f"{_prefix}{_hydra_key(k, _prefix + str(k))}"

    for k in current:
        if k not in target:
            out.append(f"~{key(k)}")
    for k, t in target.items():
        if k not in current:
            out.append(f"+{key(k)}={_hydra_value(t, _prefix + str(k))}")
            continue
        c = current[k]
        if same(c, t):
            continue
        if isinstance(c, Mapping) and isinstance(t, Mapping):
            out.extend(set_param_overrides(c, t, f"{key(k)}."))
        elif isinstance(c, Mapping) or isinstance(t, Mapping):
            out += [f"~{key(k)}", f"+{key(k)}={_hydra_value(t, key(k))}"]
        else:
            out.append(f"{key(k)}={_hydra_value(t, key(k))}")
    return out


def check_overrides_with_dvc(params_file: str | os.PathLike[str], overrides: list[str],
                             target: Mapping[str, Any]) -> None:
    """Apply ``overrides`` to a copy of ``params_file`` with DVC's own ``--set-param`` code and
    require exactly ``target``: what DVC will write is what the profile means, or an error
    naming the first key that differs."""
    import shutil
    import tempfile

    from dvc.utils.hydra import apply_overrides

    with tempfile.TemporaryDirectory(prefix="lada-profile-") as tmp:
        copy = Path(tmp) / PARAMS_FILE
        shutil.copyfile(params_file, copy)
        if overrides:
            apply_overrides(copy, overrides)
        try:
            got = read_yaml(copy)
        except ValueError as e:
            # DVC re-dumps the whole file (ruamel, 80 columns): a flow-style mapping whose keys hold
            # spaces ({"a long key": 1, ...}) wraps a key over two lines, which no YAML parser reads
            raise OverlayError(f"`dvc exp run --set-param` would write a params.yaml that does not parse "
                               f"({' '.join(str(e).split()).replace(str(copy), 'params.yaml')}); write that "
                               "mapping of params.yaml in block style") from None
    if not same(got, target):
        flat_got, flat_want = flatten(got), flatten(dict(target))
        bad = sorted(k for k in set(flat_got) | set(flat_want)
                     if k not in flat_got or k not in flat_want or not same(flat_got[k], flat_want[k]))
        raise OverlayError(f"`dvc exp run --set-param` would write params.yaml differently from the profile "
                           f"at {bad[0] if bad else '?'}: {flat_got.get(bad[0]) if bad else got!r} "
                           f"instead of {flat_want.get(bad[0]) if bad else target!r}")


def profile_applied(root: str | os.PathLike[str], profile_rel: str) -> bool:
    """Whether ``<root>/params.yaml`` is exactly HEAD's params.yaml with HEAD's ``profile_rel``
    applied (a `lada repro --profile` run's params): then its difference from HEAD is the profile,
    not an edit."""
    def show(rel: str) -> dict[str, Any]:
        text = subprocess.run(["git", "show", f"HEAD:{rel}"], cwd=root, capture_output=True, text=True,
                              timeout=10, check=True).stdout
        data = yaml.safe_load(text) or {}
        if not isinstance(data, dict):
            raise ValueError(rel)
        return data
    try:
        want = apply_overlay(show(PARAMS_FILE), show(profile_rel), profile_rel)
        return same(read_yaml(Path(root) / PARAMS_FILE), want)
    except (subprocess.SubprocessError, FileNotFoundError, ValueError, yaml.YAMLError):
        return False


def read_yaml(path: Path) -> dict[str, Any]:
    """A params file as the stages read it (PyYAML); a clear error if it is missing or not a mapping."""
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise FileNotFoundError(f"params file not found: {path}") from None
    except yaml.YAMLError as e:
        raise ValueError(f"params file {path} is not valid YAML: {' '.join(str(e).split())}") from None
    if not isinstance(data, dict):
        raise ValueError(f"params file {path} must hold a mapping at the top level, got {type(data).__name__}")
    return data


def load_params(path: str | os.PathLike[str] | None = None,
                overlay: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """``params.yaml`` (default: at :func:`repo_root`) with ``overlay`` or ``$LADA_PARAMS_OVERLAY``
    applied (:func:`apply_overlay`: a file path, relative to the root), then ``$LADA_SEED``
    applied to ``seed``."""
    root = repo_root()
    p = Path(path) if path is not None else root / PARAMS_FILE
    params = read_yaml(p)
    ov = overlay if overlay is not None else os.environ.get(OVERLAY_ENV) or None
    if ov:
        ovp = Path(ov)
        ovp = ovp if ovp.is_absolute() else root / ovp
        params = apply_overlay(params, read_yaml(ovp), relative_to_root(ovp, root))
    seed = os.environ.get(SEED_ENV)
    if seed:
        try:
            params["seed"] = int(seed)
        except ValueError:
            raise ValueError(f"{SEED_ENV}={seed!r} is not an integer") from None
    return params


def get_key(params: Mapping[str, Any], key: str) -> Any:
    """``params['a']['b']`` for ``key='a.b'``; a clear KeyError naming the missing part."""
    cur: Any = params
    for i, part in enumerate(key.split(".")):
        if not isinstance(cur, Mapping) or part not in cur:
            raise KeyError(f"params key {key!r} not found (missing {'.'.join(key.split('.')[:i + 1])!r})")
        cur = cur[part]
    return cur


def select(params: Mapping[str, Any], keys: Iterable[str] | None) -> dict[str, Any]:
    """The sub-dict of the dotted ``keys`` a stage uses (``None`` = everything)."""
    if keys is None:
        return dict(params)
    out: dict[str, Any] = {}
    for key in keys:
        parts = key.split(".")
        cur = out
        for part in parts[:-1]:
            cur = cur.setdefault(part, {})
        cur[parts[-1]] = get_key(params, key)
    return out


def params_hash(params: Mapping[str, Any], keys: Iterable[str] | None = None) -> str:
    """A 12-hex-digit hash of the selected params, independent of key order and YAML formatting."""
    blob = json.dumps(select(params, keys), sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def flatten(d: Mapping[str, Any], prefix: str = "", sep: str = ".") -> dict[str, Any]:
    """``{'a': {'b': 1}} -> {'a.b': 1}``; lists stay values."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{sep}{k}" if prefix else str(k)
        if isinstance(v, Mapping) and v:
            out.update(flatten(v, key, sep))
        else:
            out[key] = v
    return out


@dataclass(frozen=True)
class GitInfo:
    commit: str          # full sha, or "unknown" outside a git checkout
    dirty: bool          # tracked files differ from HEAD

    @property
    def short(self) -> str:
        return self.commit[:7]


# Tracked files that a `dvc repro` itself rewrites while it runs: the lock file, the .gitignore files
# DVC keeps next to its outputs, and the stages' git-tracked outputs (metrics, curves, tables, figures).
# A change to them does not make the source differ from the commit.
def _pipeline_written(path: str) -> bool:
    return path == "dvc.lock" or path.endswith(".gitignore") or path.startswith("reports/")


def git_info(root: str | os.PathLike[str] | None = None) -> GitInfo:
    """HEAD's commit and whether tracked files are modified. Untracked files do not count (DVC outputs
    and caches live untracked in the workspace), nor do the files a running `dvc repro` rewrites
    (``dvc.lock``, DVC's ``.gitignore`` files, ``reports/``): otherwise every stage after the first
    of a clean-tree repro would be tagged dirty. Under ``lada repro --profile`` (``$LADA_PROFILE``,
    the overlay's path in the repository) params.yaml does not count either if it is exactly HEAD's
    with HEAD's overlay applied: `dvc exp run` wrote it, and the commit says what it holds."""
    cwd = Path(root) if root is not None else repo_root()
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd,
                                capture_output=True, text=True, timeout=10, check=True).stdout
    except (subprocess.SubprocessError, FileNotFoundError):
        return GitInfo("unknown", False)
    paths = [line[3:].split(" -> ")[-1].strip('"') for line in status.splitlines() if line.strip()]
    changed = [p for p in paths if not _pipeline_written(p)]
    profile = os.environ.get(PROFILE_ENV)
    if PARAMS_FILE in changed and profile and profile not in changed and profile_applied(cwd, profile):
        changed.remove(PARAMS_FILE)
    return GitInfo(commit, bool(changed))


def dvc_experiment() -> str | None:
    """The DVC experiment name: DVC sets ``DVC_EXP_NAME`` for the stages of ``dvc exp run``."""
    return os.environ.get("DVC_EXP_NAME") or None


RENDER_KEYS = ("reflections", "multisample", "meshes")
BENCHMARK_KEYS = ("libero", "mimicgen")


def benchmark_of(suite: str) -> str:
    """``libero`` for a LIBERO suite (``libero_*``), ``mimicgen`` for a MimicGen variant
    (``<Task>_D<k>``) and for the real-robot twin's suites (MimicGen's table and protocol), by
    name: stages that never simulate need not import the simulators."""
    from lada.sim.base import TWIN_SUITES       # the registry's names only: no simulator

    if suite.startswith("libero_"):
        return "libero"
    if re.fullmatch(r"[A-Za-z]+_D\d+", suite) or suite in TWIN_SUITES:
        return "mimicgen"
    raise ValueError(f"suite {suite!r} is neither a LIBERO suite nor a MimicGen variant")


def image_size(params: Mapping[str, Any], suite: str) -> int | None:
    """``render.image_size.<benchmark>``: the one frame size (px, square) of a benchmark, read by its
    demonstrations and its evaluation alike so training frames and evaluation frames agree; None
    if params set none (the task protocol's own size then)."""
    sizes = (params.get("render") or {}).get("image_size")
    if sizes is None:
        return None
    if not isinstance(sizes, Mapping) or set(sizes) - set(BENCHMARK_KEYS):
        raise ValueError(f"params render.image_size must map {list(BENCHMARK_KEYS)} to a size in px, got {sizes!r}")
    size = sizes.get(benchmark_of(suite))
    if size is None:
        return None
    if isinstance(size, bool) or not isinstance(size, int) or not 8 <= size <= 2048:
        raise ValueError(f"params render.image_size.{benchmark_of(suite)} must be an integer in [8, 2048], got {size!r}")
    return size


def render_options(params: Mapping[str, Any]) -> dict[str, Any]:
    """The ``render`` section: render options the demonstration and evaluation stages share, so
    training frames and evaluation frames are rendered alike. Unknown keys are an error."""
    section = params.get("render") or {}
    unknown = sorted(set(section) - set(RENDER_KEYS) - {"image_size"})     # image_size: see image_size()
    if unknown:
        raise ValueError(f"params render: unknown keys {unknown}; known: {list(RENDER_KEYS)}")
    out: dict[str, Any] = {k: bool(section[k]) for k in RENDER_KEYS if k in section and k != "meshes"}
    if "meshes" in section:             # "full": robosuite's visual meshes, "fast": lada.sim.meshes
        from lada.sim.render import MESH_SETS

        if section["meshes"] not in MESH_SETS:
            raise ValueError(f"params render.meshes must be one of {list(MESH_SETS)}, got {section['meshes']!r}")
        out["meshes"] = str(section["meshes"])
    return out
