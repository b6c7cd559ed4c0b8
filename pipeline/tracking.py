"""MLflow tracking for stage runs: the only module of the project that talks to MLflow.

One MLflow run per stage execution, named ``<stage>@<item>`` and tagged with the stage, the git
commit and dirty flag, the params hash, the DVC experiment and ``mlflow.parentRunId``. A parent
run groups one ``dvc repro`` or one flow run; its id reaches the stage processes through the
environment variable ``LADA_PARENT_RUN_ID`` (DVC and Prefect both pass the environment on).

The store is ``sqlite:///mlflow.db`` at the project root (``$LADA_ROOT``, else the checkout holding
this package; not the working directory) unless ``MLFLOW_TRACKING_URI`` says otherwise (e.g. ``http://127.0.0.1:5000``); artifacts of the sqlite store go to ``mlartifacts/``.
An unreachable store fails the stage at :func:`stage_run` entry, before any compute.
``LADA_TRACKING=0`` switches MLflow off: the stages still write every output DVC declares, since
those files are written by :mod:`pipeline.outputs`, which this module only mirrors.

Usage in a stage::

    with stage_run("pretrain", "lada", params, keys=["pretrain", "model"], curve_path=...) as run:
        lada.train.pretrain(cfg, log_fn=run.log_fn)
        run.log_metrics_json("reports/metrics/pretrain_lada.json", summary)
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import socket
import tempfile
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

from pipeline import outputs, tagging
from pipeline.params import dvc_experiment, flatten, git_info, params_hash, select

os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

PARENT_ENV = "LADA_PARENT_RUN_ID"
TRACKING_ENV = "LADA_TRACKING"
EXPERIMENT_ENV = "LADA_MLFLOW_EXPERIMENT"
DEFAULT_EXPERIMENT = "lada"
_BAD_KEY = re.compile(r"[^A-Za-z0-9_\-. /]")
_PARAM_VALUE_MAX = 6000          # MLflow 3's limit on a param value's length
_BATCH = 100                     # params per log_batch call (MLflow's limit)
_METRICS_PER_BATCH = 1000        # metrics per log_batch call (MLflow's limit)
_FLUSH_SECONDS = 10.0            # buffered step-wise metrics reach MLflow at most this late


class TrackingStoreUnavailable(RuntimeError):
    """The MLflow tracking store cannot be reached or written."""


def project_root() -> Path:
    """Where the default store lives: ``$LADA_ROOT`` if set, else the checkout this package was
    loaded from (never the working directory: a command run from a subfolder or from /tmp tracks
    into the same ``mlflow.db``)."""
    env = os.environ.get("LADA_ROOT")
    if env:
        return Path(env).resolve()
    return Path(__file__).resolve().parent.parent


def tracking_uri(root: str | os.PathLike[str] | None = None) -> str:
    """``$MLFLOW_TRACKING_URI`` or ``sqlite:///<root>/mlflow.db`` (default root: :func:`project_root`)."""
    env = os.environ.get("MLFLOW_TRACKING_URI")
    if env:
        return env
    return f"sqlite:///{(Path(root) if root else project_root()) / 'mlflow.db'}"


def _sqlite_db(uri: str) -> Path | None:
    """The database file of a ``sqlite:///<path>`` URI; None for any other store."""
    return Path(uri[len("sqlite:///"):]) if uri.startswith("sqlite:///") else None


def check_store(uri: str | None = None, timeout: float = 3.0) -> str:
    """Fail fast with a clear message if ``uri`` cannot be used; return it otherwise.

    http(s): ``GET <uri>/health`` within ``timeout`` seconds (MLflow's own client retries for
    minutes). sqlite: the database's folder exists (or can be made) and is writable.
    """
    uri = uri or tracking_uri()
    hint = "start one with `mlflow server --backend-store-uri sqlite:///mlflow.db`, or unset MLFLOW_TRACKING_URI"
    if uri.startswith(("http://", "https://")):
        try:
            with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=timeout) as r:
                if r.status != 200:
                    raise TrackingStoreUnavailable(f"MLflow tracking server {uri} answered /health with {r.status}; {hint}")
        except (urllib.error.URLError, OSError, ValueError) as e:
            raise TrackingStoreUnavailable(
                f"MLflow tracking server {uri} is unreachable ({e}); nothing was computed. {hint}") from None
    elif (db := _sqlite_db(uri)) is not None:
        folder = db.parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=folder, prefix=".mlflow-probe-"):
                pass
            if db.exists() and not os.access(db, os.W_OK):
                raise PermissionError(f"{db} is read-only")
        except OSError as e:
            raise TrackingStoreUnavailable(
                f"MLflow tracking store {uri}: cannot write {folder} ({e}); nothing was computed.") from None
    elif uri.startswith("file:") or "://" not in uri:
        raise TrackingStoreUnavailable(
            f"MLflow tracking URI {uri!r} is a file store, which MLflow 3 deprecates; use sqlite:///mlflow.db")
    return uri


def _client(uri: str):
    from mlflow.tracking import MlflowClient
    return MlflowClient(tracking_uri=uri)


# the page the UI opens an experiment on (untagged, MLflow 3 may pick GenAI): its kind menu's values
EXPERIMENT_KIND_TAG, EXPERIMENT_KIND = "mlflow.experimentKind", "custom_model_development"


@contextlib.contextmanager
def _first_touch_serialised(uri: str) -> Iterator[None]:
    """Hold an exclusive lock on ``<db>.lock`` beside a sqlite store while it is opened.

    MLflow creates and migrates the schema when a process first opens a store. Two stages that start
    together on a new ``mlflow.db`` (``lada repro``'s two slots, a Prefect flow's tasks) otherwise
    both run the migrations, and one dies with ``duplicate column name``. Opening a store whose
    schema is current takes milliseconds, so every stage start takes the lock. No-op for http(s)."""
    db = _sqlite_db(uri)
    if db is None:
        yield
        return
    import fcntl

    with open(db.with_name(db.name + ".lock"), "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)          # released when the file closes
        yield


def _experiment_id(uri: str) -> str:
    """Get or create the experiment; the sqlite store keeps its artifacts under ``<root>/mlartifacts``."""
    with _first_touch_serialised(uri):
        return _get_or_create_experiment(uri)


def _get_or_create_experiment(uri: str) -> str:
    client = _client(uri)
    name = os.environ.get(EXPERIMENT_ENV, DEFAULT_EXPERIMENT)
    try:
        exp = client.get_experiment_by_name(name)
        if exp is not None:
            if exp.tags.get(EXPERIMENT_KIND_TAG) is None:       # made before the tag, or by hand
                client.set_experiment_tag(exp.experiment_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND)
            return exp.experiment_id
        db = _sqlite_db(uri)
        location = (db.parent / "mlartifacts").resolve().as_uri() if db is not None else None
        return client.create_experiment(name, artifact_location=location, tags={EXPERIMENT_KIND_TAG: EXPERIMENT_KIND})
    except Exception as e:  # noqa: BLE001 -- any store failure means the same thing to a stage
        if type(e).__name__ == "RestException" and "RESOURCE_ALREADY_EXISTS" in str(e):
            return client.get_experiment_by_name(name).experiment_id   # a concurrent stage created it
        raise TrackingStoreUnavailable(f"MLflow tracking store {uri} failed: {e}") from e


def _key(k: str) -> str:
    return _BAD_KEY.sub("_", k)


def numeric_items(metrics: Mapping[str, Any]) -> dict[str, float]:
    """:func:`pipeline.outputs.numeric_items` with keys cleaned to MLflow's allowed characters."""
    return outputs.numeric_items(metrics, _key)


def enabled() -> bool:
    """Tracking is on unless ``LADA_TRACKING`` is ``0``/``off``/``false``: then a stage still
    writes every DVC output (:mod:`pipeline.outputs`) and nothing reaches MLflow."""
    return os.environ.get(TRACKING_ENV, "1").strip().lower() not in ("0", "off", "false", "no")


@dataclass
class StageRun:
    """The active stage run. ``log_fn`` is what the library's ``log_fn(metrics, step)`` receives.

    The DVC outputs (curve CSV, metrics JSON) are written by :mod:`pipeline.outputs`; this class
    mirrors them to MLflow. ``run_id`` None: tracking is off (:func:`enabled`) and only the files
    are written. Step-wise metrics are buffered and sent in batches (at most ``_FLUSH_SECONDS``
    late, and at the end of the run): one synchronous sqlite ``log_batch`` per training step cost
    17 ms, ~10 s of a 600-step fine-tune on the 2-core machine (cProfile of ``lada finetune``).
    """

    run_id: str | None
    name: str
    uri: str
    curve_path: Path | None = None
    _curve: outputs.Curve = field(init=False, repr=False)
    _pending: list[Any] = field(default_factory=list, repr=False)
    _last_flush: float = field(default_factory=time.monotonic, repr=False)
    _mlflow_client: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self._curve = outputs.Curve(self.curve_path)

    def client(self) -> Any:
        if self._mlflow_client is None:
            self._mlflow_client = _client(self.uri)
        return self._mlflow_client

    def _metrics(self, metrics: Mapping[str, Any], step: int | None,
                 model_id: str | None = None) -> tuple[dict[str, float], list[Any]]:
        vals = numeric_items(metrics)
        if self.run_id is None:
            return vals, []
        from mlflow.entities import Metric
        ts = int(time.time() * 1000)
        return vals, [Metric(k, v if math.isfinite(v) else float("nan"), ts, int(step or 0), model_id=model_id)
                      for k, v in vals.items()]

    def _send(self, ms: list[Any]) -> None:
        for i in range(0, len(ms), _METRICS_PER_BATCH):
            self.client().log_batch(self.run_id, metrics=ms[i:i + _METRICS_PER_BATCH])

    def log_metrics(self, metrics: Mapping[str, Any], step: int | None = None) -> dict[str, float]:
        """Log the numeric leaves of ``metrics`` (flattened with '.') now; return them."""
        vals, ms = self._metrics(metrics, step)
        self._send(ms)
        return vals

    def log_fn(self, metrics: Mapping[str, Any], step: int) -> None:
        """Step-wise curves: to the curve CSV if any, and to MLflow (buffered, see the class)."""
        vals, ms = self._metrics(metrics, step)
        self._curve.add(step, vals)
        self._pending.extend(ms)
        if len(self._pending) >= _METRICS_PER_BATCH or time.monotonic() - self._last_flush >= _FLUSH_SECONDS:
            self.flush()

    def flush(self) -> None:
        """Send the buffered step-wise metrics."""
        pending, self._pending = self._pending, []
        self._last_flush = time.monotonic()
        if pending:
            self._send(pending)

    def log_metrics_json(self, path: str | os.PathLike[str], metrics: Mapping[str, Any]) -> None:
        """Write the DVC metrics JSON (:func:`pipeline.outputs.write_metrics`), then mirror its
        numeric leaves and the file itself to MLflow. The ``host`` record goes to MLflow as
        ``lada.host.*`` tags, not as metrics: a core count is not a result to plot."""
        p = outputs.write_metrics(path, metrics)
        self.log_metrics({k: v for k, v in metrics.items() if k != "host"})
        self.log_artifact(p, "metrics")

    def log_artifact(self, path: str | os.PathLike[str], artifact_path: str | None = None) -> None:
        """A file (table, figure, video) or a whole folder, copied into the run's artifacts."""
        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(f"artifact to log does not exist: {p}")
        if self.run_id is None:
            return
        client = self.client()
        if p.is_dir():
            client.log_artifacts(self.run_id, str(p), artifact_path)
        else:
            client.log_artifact(self.run_id, str(p), artifact_path)

    def log_checkpoint(self, path: str | os.PathLike[str], name: str, metrics: Mapping[str, Any] | None = None,
                       params: Mapping[str, Any] | None = None, model_type: str = "lada",
                       load: str | None = None) -> str | None:
        """Register a checkpoint as an MLflow model of this run, without copying its bytes.

        The checkpoint stays where DVC caches it (a fine-tuned tiny model is 36 MB, a ViT-L/14 one
        ~1.7 GB; a copy per run would double the disk a study takes), so it is an *external*
        LoggedModel: the experiment's Models tab lists it with its source run, ``params`` (flattened),
        ``metrics`` (numeric leaves; MLflow also records them on the source run, so pass the
        run's own keys, e.g. ``{"heldout": ...}``) and tags naming the file, its sha256 and how to use it (``load``,
        default: ``lada.policy.load_policy(<path>)``, which rebuilds a fine-tuned policy). Returns the model id (None when tracking is off)."""
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"checkpoint to log does not exist: {p}")
        if self.run_id is None:
            return None
        import mlflow
        from lada.hashing import file_sha256
        tags = {"lada.checkpoint": str(p), "lada.checkpoint.sha256": file_sha256(p),
                "lada.checkpoint.bytes": str(p.stat().st_size),
                "lada.load": load or f"lada.policy.load_policy({str(p)!r})"}
        flat = {_key(k): _param_value(v) for k, v in flatten(params or {}).items()}
        run = self.client().get_run(self.run_id)
        model = mlflow.create_external_model(name=name, source_run_id=self.run_id, tags=tags, params=flat,
                                             model_type=model_type, experiment_id=run.info.experiment_id)
        self._send(self._metrics(metrics or {}, 0, model.model_id)[1])
        return model.model_id

    def write_outputs(self) -> None:
        """The curve CSV (once, at the end of the run), mirrored to MLflow."""
        written = self._curve.write()
        if written is not None:
            self.log_artifact(written, "curves")


def run_tags(stage: str, item: str | None, params: Mapping[str, Any], keys: list[str] | None,
             parent: str | None) -> dict[str, str]:
    g = git_info()
    tags = {
        "stage": stage,
        "role": tagging.stage_role(stage),
        "item": item or "",
        "git.commit": g.commit,
        "git.dirty": str(g.dirty).lower(),
        "mlflow.source.git.commit": g.commit,
        "params.hash": params_hash(params, keys),
        "dvc.experiment": dvc_experiment() or "",
    }
    if "profile" in params:
        tags["profile"] = str(params["profile"])
    if os.environ.get("LADA_SEED"):
        tags["seed"] = os.environ["LADA_SEED"]
    if parent:
        tags["mlflow.parentRunId"] = parent
    return tags


@contextlib.contextmanager
def stage_run(stage: str, item: str | None, params: Mapping[str, Any], parent: str | None = None,
              keys: list[str] | None = None, curve_path: str | os.PathLike[str] | None = None,
              tags: Mapping[str, str] | None = None) -> Iterator[StageRun]:
    """One MLflow run for one stage execution, named ``<stage>@<item>`` (``<stage>`` without an item).

    ``params``: the params (``keys`` selects the dotted keys this stage uses, for the params and the
    hash). ``parent``: the parent run id, default ``$LADA_PARENT_RUN_ID``. ``curve_path``: where the
    step-wise metrics of :meth:`StageRun.log_fn` are written as CSV at the end. ``tags``: the run's
    own (``variant`` and ``seed`` of a training or evaluation run: the UI's "Group by" keys that
    gather a variant's seed replicas). The store is checked
    first; the run ends FAILED if the body raises (tagged ``error``), KILLED on SIGTERM or SIGINT;
    a RUNNING run of the same name whose process is gone (SIGKILL) is closed KILLED first.
    """
    name = f"{stage}@{item}" if item else stage
    if not enabled():            # the stage's files only (pipeline.outputs); no store is touched
        run = StageRun(None, name, "", Path(curve_path) if curve_path else None)
        try:
            yield run
        finally:
            run.write_outputs()
        return
    uri = check_store()          # before importing mlflow (seconds): an unreachable store fails at once
    import mlflow
    exp = _experiment_id(uri)
    parent = parent or os.environ.get(PARENT_ENV) or None
    chosen = select(params, keys)
    mlflow.set_tracking_uri(uri)
    close_stale_runs(uri, exp, name)
    all_tags = {**run_tags(stage, item, params, keys, parent), PID_TAG: str(os.getpid()),
                HOST_TAG: socket.gethostname(), **tagging.host_tags(), **(tags or {})}
    active = mlflow.start_run(experiment_id=exp, run_name=name, tags=all_tags)
    status, error = "FAILED", None
    try:
        with _signals_end_the_run():
            run = StageRun(active.info.run_id, name, uri, Path(curve_path) if curve_path else None)
            _log_params(run, chosen)
            try:
                yield run
            finally:
                run.flush()
                run.write_outputs()          # a failed run keeps the curve up to its last step
        status = "FINISHED"
    except (StageKilled, KeyboardInterrupt) as e:
        status, error = "KILLED", f"killed by {e}" if isinstance(e, StageKilled) else "killed by SIGINT"
        raise
    except BaseException as e:
        error = f"{type(e).__name__}: {e}"
        raise
    finally:
        with contextlib.suppress(Exception):
            if error:
                _client(uri).set_tag(active.info.run_id, ERROR_TAG, " ".join(error.split())[:_PARAM_VALUE_MAX])
        mlflow.end_run(status)


PID_TAG, HOST_TAG, ERROR_TAG = "lada.pid", "lada.host", "error"


class StageKilled(SystemExit):
    """SIGTERM reached a stage: its run ends KILLED, the process exits 128 + the signal number."""

    def __init__(self, signum: int) -> None:
        super().__init__(128 + signum)
        self.signum = signum

    def __str__(self) -> str:
        import signal
        return signal.Signals(self.signum).name


@contextlib.contextmanager
def _signals_end_the_run() -> Iterator[None]:
    """While the run is open, SIGTERM raises :class:`StageKilled` (SIGINT already raises
    KeyboardInterrupt), so the run is closed KILLED instead of staying RUNNING. Main thread only."""
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise StageKilled(signum)
    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def close_stale_runs(uri: str, experiment_id: str, name: str) -> list[str]:
    """Runs named ``name`` still RUNNING whose process (tags ``lada.pid`` on this ``lada.host``) is
    gone — killed with SIGKILL, or a lost machine — are closed KILLED and tagged; returns their ids.
    A run of another host, or without the tags, is left alone (it may still be running)."""
    client = _client(uri)
    stale = []
    runs = client.search_runs([experiment_id], filter_string=f"attributes.run_name = '{name}' "
                                                             f"and attributes.status = 'RUNNING'")
    for r in runs:
        pid, host = r.data.tags.get(PID_TAG), r.data.tags.get(HOST_TAG)
        if host == socket.gethostname() and pid and pid.isdigit() and not _alive(int(pid)):
            client.set_tag(r.info.run_id, ERROR_TAG, f"process {pid} ended without closing the run; "
                                                     f"closed when {name} ran again")
            client.set_terminated(r.info.run_id, "KILLED")
            stale.append(r.info.run_id)
    return stale


def _param_value(v: Any) -> str:
    """A params leaf as MLflow stores it: strings as they are, anything else as JSON, cut to MLflow's limit."""
    return (v if isinstance(v, str) else json.dumps(v, default=str))[:_PARAM_VALUE_MAX]


def _log_params(run: StageRun, params: Mapping[str, Any]) -> None:
    from mlflow.entities import Param
    ps = [Param(_key(k), _param_value(v)) for k, v in flatten(params).items()]
    client = run.client()
    for i in range(0, len(ps), _BATCH):
        client.log_batch(run.run_id, params=ps[i:i + _BATCH])


def start_parent(name: str, tags: Mapping[str, str] | None = None,
                 root: str | os.PathLike[str] | None = None) -> str:
    """Create the parent run that groups one ``dvc repro`` or one flow run, export its id in
    ``$LADA_PARENT_RUN_ID`` for the stage processes, and return it. Checks the store first.
    ``root``: the project the flow runs (its ``mlflow.db`` unless ``$MLFLOW_TRACKING_URI``).
    Tracking off (:func:`enabled`): no run, returns ``""``."""
    if not enabled():
        return ""
    uri = check_store(tracking_uri(root))
    exp = _experiment_id(uri)
    g = git_info()
    all_tags = {"stage": "parent", "git.commit": g.commit, "git.dirty": str(g.dirty).lower(),
                "mlflow.source.git.commit": g.commit, "dvc.experiment": dvc_experiment() or "", **(tags or {})}
    run = _client(uri).create_run(exp, run_name=name, tags=all_tags)
    os.environ[PARENT_ENV] = run.info.run_id
    return run.info.run_id


def end_parent(run_id: str, status: str = "FINISHED", root: str | os.PathLike[str] | None = None) -> None:
    """Close the parent run (``FINISHED``/``FAILED``/``KILLED``) and drop it from the environment."""
    if not run_id:
        return
    _client(tracking_uri(root)).set_terminated(run_id, status)
    if os.environ.get(PARENT_ENV) == run_id:
        del os.environ[PARENT_ENV]


@contextlib.contextmanager
def parent_run(name: str, tags: Mapping[str, str] | None = None,
               root: str | os.PathLike[str] | None = None) -> Iterator[str]:
    """``with parent_run("repro") as run_id:`` — children started inside inherit the id via the env."""
    previous = os.environ.get(PARENT_ENV)
    run_id = start_parent(name, tags, root)
    status = "FAILED"
    try:
        yield run_id
        status = "FINISHED"
    finally:
        end_parent(run_id, status, root)
        if previous is not None:
            os.environ[PARENT_ENV] = previous
