"""Shared fixture factories. Heavy objects (the tiny model) are built once per session."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
# stage commands run inside MLflow runs: tests track into a throw-away store, never the repo's.
# One scratch folder per test session, made only where the caller set neither variable (a
# default argument of setdefault would make one on every import) and removed when pytest exits.
if "LADA_CURVES_DIR" not in os.environ or "MLFLOW_TRACKING_URI" not in os.environ:
    _scratch = tempfile.mkdtemp(prefix="lada-tests-")
    atexit.register(shutil.rmtree, _scratch, ignore_errors=True)
    os.environ.setdefault("LADA_CURVES_DIR", os.path.join(_scratch, "curves"))
    os.environ.setdefault("MLFLOW_TRACKING_URI", f"sqlite:///{_scratch}/mlflow.db")


def make_actions(n: int, seed: int = 0, scale_t: float = 0.03, scale_r: float = 0.3) -> np.ndarray:
    """(n, 7) canonical actions spread over the default bins."""
    rng = np.random.default_rng(seed)
    a = np.empty((n, 7))
    a[:, :3] = rng.uniform(-scale_t, scale_t, (n, 3))
    a[:, 3:6] = rng.uniform(-scale_r, scale_r, (n, 3))
    a[:, 6] = rng.integers(0, 2, n)
    return a


@pytest.fixture
def actions_factory():
    return make_actions


@pytest.fixture(scope="session")
def tiny_model():
    import torch

    from lada.model import LadaModel, ModelConfig

    torch.manual_seed(0)
    return LadaModel(ModelConfig(chunk=4))
