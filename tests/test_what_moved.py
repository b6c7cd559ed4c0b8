"""scripts/what_moved.py, which docs/measurements.md reads the generalization study's failures
through: on a real LIBERO episode it must name the object a policy moved, and none where the
policy held still."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("what_moved", ROOT / "scripts" / "what_moved.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_init_lists_read_ranges_and_single_ids():
    assert _script()._inits("0-3,7") == [0, 1, 2, 3, 7]


@pytest.mark.slow
def test_the_expert_moves_and_lifts_the_bowl_and_a_still_policy_moves_nothing():
    """libero_goal task 4 ("put the bowl on top of the cabinet"), init 0: the scripted expert's
    recorded actions, replayed through the evaluator's episode loop, succeed and move the bowl,
    lifted; zero motion (the gripper held open) moves nothing and fails."""
    from lada.policy import ReplayPolicy
    from lada.sim.base import get_suite, make_expert
    from lada.sim.demos import horizon, run_expert
    from lada.sim.episode import protocol_env, protocol_for
    from pipeline.params import image_size, load_params, render_options

    wm = _script()
    params = load_params(ROOT / "params.yaml")
    task = get_suite("libero_goal")[4]
    assert "bowl on top of the cabinet" in task.instruction
    proto = protocol_for(task, {**render_options(params), "image_size": image_size(params, "libero_goal")})
    env = protocol_env(task, proto, wrist=False)
    try:
        env.reset(0)
        ep = run_expert(env, make_expert(task), task, horizon(task))
        assert ep is not None, "the expert failed from init state 0"
        [row] = wm.episode_rows(env, ReplayPolicy(ep["actions"], task.protocol.action_chunk), task, [0], proto)
        assert row["success"] and row["moved_most"] is not None and "bowl" in row["moved_most"], row
        assert row["lifted"] and row["moved_m"] >= wm.MOVED_M, row
        still = np.zeros((8, 7))
        still[:, 6] = -1.0                          # open
        [row] = wm.episode_rows(env, ReplayPolicy(still, task.protocol.action_chunk), task, [0], proto)
        assert not row["success"] and row["moved_most"] is None, row
    finally:
        env.close()
