"""Seeded init states: the sampled object poses (and robot joint noise) of N scenes, as ``.npz``.

File layout (no pickle): ``pose__<object>`` (N, 4) float64 = table-frame x, y, z and yaw for every
object of the variant (fixtures included), ``robot_qpos`` (N, 7), ``seed`` () int64 and ``variant``
() str. The 50 evaluation scenes of each variant ship in ``init_states/<variant>.npz``;
:func:`write_init_states` regenerates them from the seed.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from lada.sim.mimicgen.variants import PANDA_INIT_QPOS, ROBOT_QPOS_NOISE, get_variant

INIT_DIR = Path(__file__).with_name("init_states")
DEFAULT_SEED = 0
NUM_EVAL_INITS = 50
DEMO_SALT = 1_000_003          # demonstration scenes come from the stream [DEMO_SALT, seed]


def sample_init_states(variant: str, n: int, seed: int | list[int]) -> dict[str, np.ndarray]:
    """Draw ``n`` non-overlapping scenes -> {``pose__<obj>``: (n, 4), ``robot_qpos``: (n, 7)}.

    Rejection sampling, vectorised: draw many candidate scenes at once, keep those whose objects
    are pairwise at least ``radius_i + radius_j`` apart, take the first ``n``.
    """
    if n <= 0:
        raise ValueError(f"need a positive number of init states, got {n}")
    spec = get_variant(variant)
    rng = np.random.default_rng(seed)
    kept: list[np.ndarray] = []
    have = 0
    radii = np.array([p.radius for p in spec.placements])
    min_d = radii[:, None] + radii[None, :]
    iu = np.triu_indices(len(radii), 1)
    for _ in range(100):
        m = max(64, 8 * n)
        # (m, K, 4): x, y, z, yaw per object
        lo = np.array([[p.x[0], p.y[0], p.z, p.yaw[0]] for p in spec.placements])
        hi = np.array([[p.x[1], p.y[1], p.z, p.yaw[1]] for p in spec.placements])
        cand = lo + (hi - lo) * rng.random((m, len(radii), 4))
        xy = cand[:, :, :2]
        d = np.linalg.norm(xy[:, :, None, :] - xy[:, None, :, :], axis=-1)     # (m, K, K)
        ok = np.all(d[:, iu[0], iu[1]] >= min_d[iu], axis=1)
        kept.append(cand[ok])
        have += int(ok.sum())
        if have >= n:
            break
    else:
        raise RuntimeError(f"{variant}: could not place {n} non-overlapping scenes (ranges too tight)")
    poses = np.concatenate(kept)[:n]
    robot = np.asarray(PANDA_INIT_QPOS) + ROBOT_QPOS_NOISE * rng.standard_normal((n, 7))
    out = {f"pose__{p.name}": poses[:, k] for k, p in enumerate(spec.placements)}
    out["robot_qpos"] = robot
    return out


def write_init_states(variant: str, n: int = NUM_EVAL_INITS, seed: int = DEFAULT_SEED,
                      path: str | os.PathLike | None = None) -> Path:
    """Sample ``n`` scenes of ``variant`` from ``seed`` and write them atomically (default: the shipped file)."""
    path = Path(path) if path is not None else INIT_DIR / f"{variant}.npz"
    arrays = sample_init_states(variant, n, seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".npz", dir=path.parent)
    os.close(fd)
    try:
        np.savez(tmp, seed=np.int64(seed), variant=np.str_(variant), **arrays)
        os.chmod(tmp, 0o644)      # mkstemp makes 0600; shipped files must be world-readable
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def load_init_states(variant: str, path: str | os.PathLike | None = None) -> dict[str, np.ndarray]:
    """Read an init-state file -> the arrays of :func:`sample_init_states`; checks every key and shape."""
    spec = get_variant(variant)
    path = Path(path) if path is not None else INIT_DIR / f"{variant}.npz"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no init states for {variant}; write them with "
                                f"lada.sim.mimicgen.write_init_states({variant!r}, n, seed)")
    with np.load(path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files}
    if str(data.get("variant", "")) != variant:
        raise ValueError(f"{path}: holds init states of {data.get('variant')!r}, not {variant!r}")
    n = data["robot_qpos"].shape[0] if "robot_qpos" in data else -1
    if n <= 0 or data["robot_qpos"].shape != (n, 7):
        raise ValueError(f"{path}: key 'robot_qpos' must be (N, 7), got {data.get('robot_qpos', np.empty(0)).shape}")
    for p in spec.placements:
        key = f"pose__{p.name}"
        if key not in data or data[key].shape != (n, 4) or not np.all(np.isfinite(data[key])):
            raise ValueError(f"{path}: key {key!r} must be a finite (N={n}, 4) array")
    return {k: v for k, v in data.items() if k not in ("seed", "variant")}
