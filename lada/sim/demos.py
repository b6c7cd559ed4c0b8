"""Record-then-render demonstrations for any registered suite, written as TFDS-layout RLDS.

Rendering dominates CPU cost, so generation has three resumable passes:

1. **record**: the suite's scripted expert runs with no cameras; every step's flattened simulator
   state, robot state and action is kept. Only episodes where the env's own success check fires
   are saved (``<out>/states/<task>/<idx>.npz``); failures are counted in a small marker file
   (``<idx>.failed.json``) so a resumed run does not redo them, and are never written as data.
2. **render**: frames are rendered from the saved states every ``frame_stride`` steps through the
   one render path (:mod:`lada.sim.render`), in the worker that recorded them (one job per
   episode: see ``_demo_job``), and stored encoded (``<out>/frames/<size>/<task>/<idx>.npz``).
   Re-rendering at 256² needs no expert.
3. **write**: all rendered episodes become ``<out>/<suite>/<version>/`` via
   :class:`lada.data.rlds.RldsWriter`. Actions are the env's OSC_POSE actions, unconverted.

Demonstration episode ``idx`` starts from a fresh placement sampled by the env's own placement
initializer with seed ``seed + idx`` when the env offers ``reset_random(seed)`` (LIBERO does), so
training scenes are not the 50 evaluation init states; otherwise from init state ``idx``.
"""

from __future__ import annotations

import io
import json
import multiprocessing as mp
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from lada.sim.base import TaskSpec


@dataclass(frozen=True)
class DemoConfig:
    per_task: int = 50                  # demonstration attempts per task
    workers: int = 2
    image_size: int = 128
    wrist: bool = False
    frame_stride: int = 1               # render (and keep) every k-th step
    image_encoding: str = "jpeg"
    jpeg_quality: int = 95
    episodes_per_shard: int = 64
    seed: int = 1000                    # demo idx uses seed + idx (evaluation uses init states, seed 7)
    max_steps: int | None = None        # default: the task's demonstration horizon (horizon())
    reflections: bool = True            # render options (lada.sim.render.RenderConfig); the eval
    shadows: bool = True                # protocol must use the same ones (params `render`)
    multisample: bool = True
    meshes: str = "full"                # "full" or "fast" visual meshes (lada.sim.meshes)
    version: str = "1.0.0"

    def __post_init__(self) -> None:
        if self.per_task <= 0 or self.workers < 0 or self.frame_stride <= 0:
            raise ValueError(f"DemoConfig needs per_task > 0, workers >= 0, frame_stride > 0: {self}")
        if self.image_encoding not in ("jpeg", "png"):
            raise ValueError(f"DemoConfig.image_encoding must be jpeg or png, got {self.image_encoding!r}")

    def render_options(self) -> dict[str, Any]:
        return {"image_size": self.image_size, "wrist": self.wrist, "reflections": self.reflections,
                "shadows": self.shadows, "multisample": self.multisample, "meshes": self.meshes}


# ----------------------------------------------------------------------------- atomic files
def _save_npz(path: Path, **arrays: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def _save_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def state_path(out: Path, task: TaskSpec, idx: int) -> Path:
    return out / "states" / task.name / f"{idx:03d}.npz"


EVALUATION_ONLY = ("episode.py", "pool.py", "records.py", "rollout.py")   # the policy evaluator: no recording runs them


def recording_sources() -> list[Path]:
    """The source files a recording depends on: every ``lada.sim`` module but the evaluator's.
    ``dvc.yaml`` lists the same files as the ``demos`` deps (a test checks they agree), so an
    evaluator change neither re-records the demonstrations nor invalidates their resume state."""
    root = Path(__file__).resolve().parent
    return [f for f in sorted(root.rglob("*.py")) if f.relative_to(root).as_posix() not in EVALUATION_ONLY]


def recording_fingerprint(cfg: DemoConfig) -> dict[str, Any]:
    """What the recorded states depend on: the simulator and expert code (:func:`recording_sources`),
    the simulator versions, and the recording options. Resuming reuses states only
    when this is unchanged, so fixing an expert re-records instead of silently keeping old episodes."""
    import hashlib

    from lada.sim.libero import sim_versions

    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in recording_sources():
        h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes() + b"\0")
    return {"lada_sim_sources": h.hexdigest()[:16], "sim_versions": sim_versions(),
            "seed": cfg.seed, "max_steps": cfg.max_steps}


def _check_resume(out: Path, cfg: DemoConfig) -> None:
    """Keep ``out``'s states and frames only if they were made by the same code and options."""
    import shutil

    mark = out / "states" / "fingerprint.json"
    want = recording_fingerprint(cfg)
    have = json.loads(mark.read_text()) if mark.exists() else None
    if have != want and any(d.exists() for d in (out / "states", out / "frames")):
        print(f"{out}: recorded with other code or options ({have} != {want}); recording again")
        for d in (out / "states", out / "frames"):
            shutil.rmtree(d, ignore_errors=True)
    _save_json(mark, want)


def frames_path(out: Path, task: TaskSpec, idx: int, cfg: DemoConfig) -> Path:
    """Rendered frames of one recorded episode. The folder names every option that changes pixels
    (size, reflections, shadows, multisampling, wrist, stride, meshes), so a resumed run never reuses frames
    rendered with other options; the recorded states (no pixels) are shared by all of them."""
    tag = (f"{cfg.image_size}px-refl{int(cfg.reflections)}-shadow{int(cfg.shadows)}-msaa{int(cfg.multisample)}"
           f"-wrist{int(cfg.wrist)}-stride{cfg.frame_stride}-nocoll"      # collision geoms hidden (render.py)
           + ("" if cfg.meshes == "full" else f"-mesh{cfg.meshes}"))
    return out / "frames" / tag / task.name / f"{idx:03d}.npz"


# ----------------------------------------------------------------------------- per-process env cache
_ENV: dict[str, Any] = {"key": None, "env": None}


def _env_for(task: TaskSpec, render_options: dict[str, Any]) -> Any:
    from lada.sim.base import make_env

    key = (task.suite, task.task_id, tuple(sorted(render_options.items())))
    if _ENV["key"] != key:
        if _ENV["env"] is not None:
            _ENV["env"].close()
        _ENV["env"], _ENV["key"] = make_env(task, **render_options), key
    return _ENV["env"]


def _reset(env: Any, idx: int, seed: int) -> None:
    if hasattr(env, "reset_random"):
        env.reset_random(seed + idx)
    else:
        env.reset(idx % env_num_inits(env))


def env_num_inits(env: Any) -> int:
    return int(getattr(env, "num_inits", None) or len(getattr(env, "init_states")))


def horizon(task: TaskSpec, max_steps: int | None = None) -> int:
    """Step limit of a demonstration: ``max_steps`` if given, else the task's demonstration horizon
    (MimicGen: 400, ThreePieceAssembly 500) where it has one, else its evaluation protocol's."""
    if max_steps:
        return int(max_steps)
    return int(task.extra.get("demo_horizon") or task.protocol.max_steps)


def run_expert(env: Any, expert: Any, task: TaskSpec, max_steps: int) -> dict[str, np.ndarray] | None:
    """Run the expert from the env's current reset; ``None`` unless the env's success check fires.

    Returns states (T, S) float64 (state *before* each action), robot_state (T, R) float32 and
    actions (T, 7) float32; the episode ends at the first step whose ``done`` is true.
    """
    wait = np.asarray(task.protocol.wait_action, dtype=np.float64)
    for _ in range(task.protocol.num_wait_steps):      # objects settle, as at evaluation
        env.step(wait)
    expert.reset(env)
    states, robot, actions = [], [], []
    for _ in range(max_steps):
        states.append(env.get_state())
        robot.append(env.robot_state() if hasattr(env, "robot_state") else np.zeros(0, np.float32))
        a = np.asarray(expert.act(env), dtype=np.float64)
        actions.append(a)
        if env.step(a):
            return {"states": np.stack(states), "robot_state": np.stack(robot).astype(np.float32),
                    "actions": np.stack(actions).astype(np.float32)}
    return None


def _record(env: Any, task: TaskSpec, idx: int, cfg: DemoConfig, out: str) -> bool:
    """Record one demonstration's states (or its failure marker); True if the expert succeeded."""
    from lada.sim.base import make_expert

    _reset(env, idx, cfg.seed)
    scene = env.get_scene() if hasattr(env, "get_scene") else np.zeros(0)
    try:
        ep = run_expert(env, make_expert(task), task, horizon(task, cfg.max_steps))
        reason = "no success within max_steps"
    except Exception as e:          # an unstable episode is a failed demo, not a failed run
        ep, reason = None, f"{type(e).__name__}: {e}"
    path = state_path(Path(out), task, idx)
    if ep is None:
        _save_json(path.with_suffix(".failed.json"), {"task": task.name, "idx": idx, "reason": reason})
        return False
    _save_npz(path, **ep, scene=scene, seed=np.int64(cfg.seed + idx), instruction=np.array(task.instruction))
    return True


def _encode(frames: np.ndarray, encoding: str, quality: int) -> tuple[np.ndarray, np.ndarray]:
    """(T, H, W, 3) uint8 -> encoded bytes concatenated (N,) uint8 and offsets (T+1,) int64 (no pickle)."""
    from PIL import Image

    blobs = []
    for f in frames:
        buf = io.BytesIO()
        Image.fromarray(f).save(buf, format="JPEG" if encoding == "jpeg" else "PNG",
                                **({"quality": quality} if encoding == "jpeg" else {}))
        blobs.append(np.frombuffer(buf.getvalue(), dtype=np.uint8))
    offsets = np.concatenate([[0], np.cumsum([len(b) for b in blobs])]).astype(np.int64)
    return np.concatenate(blobs), offsets


def _split(data: np.ndarray, offsets: np.ndarray) -> list[bytes]:
    return [data[offsets[i]:offsets[i + 1]].tobytes() for i in range(len(offsets) - 1)]


def _render(env: Any, task: TaskSpec, idx: int, cfg: DemoConfig, out: str) -> None:
    """Render one saved demonstration's states every ``frame_stride`` steps into its frames file."""
    with np.load(state_path(Path(out), task, idx), allow_pickle=False) as z:
        states = z["states"][:: cfg.frame_stride]
        if "scene" in z.files and hasattr(env, "set_scene"):
            env.set_scene(z["scene"])            # fixture placements of that episode's reset
    frames = {cam: [] for cam in ("image", "wrist_image")}
    for s in states:
        views = list(env.render_state(s).values())     # [agentview, (wrist)]
        frames["image"].append(views[0])
        if cfg.wrist:
            frames["wrist_image"].append(views[1])
    arrays: dict[str, np.ndarray] = {}
    for key, fs in frames.items():
        if fs:
            arrays[f"{key}_bytes"], arrays[f"{key}_offsets"] = _encode(np.stack(fs), cfg.image_encoding,
                                                                      cfg.jpeg_quality)
    _save_npz(frames_path(Path(out), task, idx, cfg), **arrays)


def _todo(out: Path, task: TaskSpec, idx: int, cfg: DemoConfig) -> str | None:
    """What one episode still needs: "record" (neither its states nor its failure marker exist),
    "render" (states without frames for ``cfg``'s pixel options), or None (done, or failed)."""
    state = state_path(out, task, idx)
    if state.exists():
        return None if frames_path(out, task, idx, cfg).exists() else "render"
    return None if state.with_suffix(".failed.json").exists() else "record"


def _demo_job(job: tuple[TaskSpec, int, DemoConfig, str]) -> tuple[str, int, bool | None, bool]:
    """Worker: one episode's missing steps, recording then rendering, in this process's env.

    One job per episode rather than a pool per phase: the render of an episode reuses the env that
    recorded it (set state, ``forward()``, render is the same path either way, so the frames are
    the ones a fresh env renders), so each worker builds its env and pays its start-up once per
    task instead of once per phase. Returns (task name, index, recorded: True/False, or None when
    already recorded earlier, rendered)."""
    task, idx, cfg, out = job
    env = _env_for(task, cfg.render_options())
    recorded = _record(env, task, idx, cfg, out) if _todo(Path(out), task, idx, cfg) == "record" else None
    rendered = _todo(Path(out), task, idx, cfg) == "render"      # recorded now or before, not yet rendered
    if rendered:
        _render(env, task, idx, cfg, out)
    return task.name, idx, recorded, rendered


def _map(fn: Callable, jobs: list, workers: int, progress: Callable[[str, Any], None] | None,
         stage: str) -> list:
    if not jobs:
        return []
    results = []
    if workers == 0:
        for j in jobs:
            results.append(fn(j))
            if progress:
                progress(stage, results[-1])
        return results
    # spawn: MuJoCo GL contexts do not survive fork; chunks keep one task per worker for env reuse.
    with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
        for r in pool.imap_unordered(fn, jobs, chunksize=max(1, min(8, len(jobs) // (4 * workers) or 1))):
            results.append(r)
            if progress:
                progress(stage, r)
    return results


def generate(suite: str, out: str | Path, cfg: DemoConfig = DemoConfig(), task_ids: list[int] | None = None,
             progress: Callable[[str, Any], None] | None = None) -> dict[str, Any]:
    """Generate (or resume) a suite's demonstrations under ``out``; returns a stats dict.

    ``progress(stage, (task, idx, ok))`` is called per finished job, stage in record/render.
    """
    from lada.sim.base import get_suite

    out = Path(out)
    tasks = [t for t in get_suite(suite) if task_ids is None or t.task_id in task_ids]
    if task_ids is not None and len(tasks) != len(set(task_ids)):
        raise ValueError(f"{suite}: task ids {task_ids} not all in the suite")
    _check_resume(out, cfg)

    def report(_: str, r: tuple[str, int, bool | None, bool]) -> None:
        name, idx, recorded, rendered = r
        if progress and recorded is not None:
            progress("record", (name, idx, recorded))
        if progress and rendered:
            progress("render", (name, idx, True))

    jobs = [(t, i, cfg, str(out)) for t in tasks for i in range(cfg.per_task) if _todo(out, t, i, cfg)]
    _map(_demo_job, jobs, cfg.workers, report, "demo")
    stats = write_rlds(suite, out, tasks, cfg)
    _save_json(out / "demos_stats.json", stats)
    return stats


def write_rlds(suite: str, out: Path, tasks: list[TaskSpec], cfg: DemoConfig) -> dict[str, Any]:
    """Write every rendered successful episode to ``<out>/<suite>/<version>`` (deterministic order)."""
    from lada.data.rlds import RldsWriter
    from lada.sim.libero import sim_versions

    writer = RldsWriter(out, suite, version=cfg.version, episodes_per_shard=cfg.episodes_per_shard,
                        image_encoding=cfg.image_encoding, jpeg_quality=cfg.jpeg_quality,
                        description=f"{suite} scripted-expert demonstrations (record-then-render)")
    per_task: dict[str, dict[str, int]] = {}
    steps = 0
    for t in tasks:
        n_ok = n_fail = 0
        for i in range(cfg.per_task):
            sp = state_path(out, t, i)
            if sp.with_suffix(".failed.json").exists():
                n_fail += 1
            if not sp.exists():
                continue
            with np.load(sp, allow_pickle=False) as z, \
                    np.load(frames_path(out, t, i, cfg), allow_pickle=False) as f:
                actions = z["actions"][:: cfg.frame_stride]
                robot = z["robot_state"][:: cfg.frame_stride]
                T = len(actions)
                obs: dict[str, Any] = {"image": _split(f["image_bytes"], f["image_offsets"])}
                if cfg.wrist:
                    obs["wrist_image"] = _split(f["wrist_image_bytes"], f["wrist_image_offsets"])
                if robot.size:
                    obs["state"] = robot
                if len(obs["image"]) != T:
                    raise ValueError(f"{frames_path(out, t, i, cfg)}: {len(obs['image'])} frames "
                                     f"for {T} steps (rendered with another frame_stride?)")
            writer.write_episode({
                "steps": {"observation": obs, "action": actions, "language_instruction": t.instruction,
                          "reward": (np.arange(T) == T - 1).astype(np.float32)},
                "episode_metadata": {"file_path": f"{suite}/{t.name}/{i:03d}"}})
            n_ok += 1
            steps += T
        per_task[t.name] = {"success": n_ok, "failed": n_fail}
    info = writer.close()
    return {"suite": suite, "episodes": sum(v["success"] for v in per_task.values()),
            "failed": sum(v["failed"] for v in per_task.values()), "steps": steps, "per_task": per_task,
            "config": asdict(cfg), "sim_versions": sim_versions(), "dataset_dir": str(writer.version_dir),
            "dataset_info": info}


def _report_job(job: tuple[TaskSpec, list[int], int | None]) -> tuple[int, list[bool]]:
    from lada.sim.base import make_expert

    task, inits, max_steps = job
    env = _env_for(task, {})
    expert = make_expert(task)
    res = []
    for i in inits:
        env.reset(i)
        try:
            res.append(run_expert(env, expert, task, horizon(task, max_steps)) is not None)
        except Exception:
            res.append(False)
    return task.task_id, res


def report(suite: str, task_ids: list[int] | None = None, inits: list[int] | None = None, workers: int = 2,
           progress: Callable[[str, Any], None] | None = None) -> dict[int, list[bool]]:
    """Run the expert on the official init states without writing data -> task_id -> successes."""
    from lada.sim.base import get_suite

    tasks = [t for t in get_suite(suite) if task_ids is None or t.task_id in task_ids]
    # One job per (task, chunk of inits): env reuse within a job, parallelism across jobs.
    jobs = []
    for t in tasks:
        idx = list(range(t.num_inits)) if inits is None else list(inits)
        step = max(1, -(-len(idx) // max(1, workers if len(tasks) < workers else 1)))
        jobs += [(t, idx[k:k + step], None) for k in range(0, len(idx), step)]
    out: dict[int, list[bool]] = {t.task_id: [] for t in tasks}
    for tid, res in _map(_report_job, jobs, workers, progress, "report"):
        out[tid] += res
    return out
