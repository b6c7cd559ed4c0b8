"""Seeded visual perturbations of the render path (lada.sim.perturb): visual fields only, per episode."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, replace

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from lada.sim import perturb as P  # noqa: E402
from lada.sim.base import EvalProtocol, get_suite, make_env  # noqa: E402

ALL = ("camera:0.05", "camera_rot:0.1", "light:0.5", "light_dir:0.5", "table_color:0.8", "object_color:0.8")


def test_specs_parse_to_canonical_sorted_strings():
    assert P.parse("camera:0.05") == P.Perturbation("camera", 0.05)
    assert P.canonical(["light:0.30", " camera:5e-2"]) == ("camera:0.05", "light:0.3")
    assert P.canonical("table_color:1") == ("table_color:1",)
    assert P.canonical(None) == () and P.canonical([]) == ()
    assert set(P.FAMILIES) == {"camera", "camera_rot", "light", "light_dir", "table_color", "object_color"}
    assert all(f.doc and f.unit and f.max_magnitude > 0 for f in P.FAMILIES.values())
    proto = EvalProtocol(max_steps=5, perturb=["light:0.3", "camera:0.05"])
    assert proto.perturb == ("camera:0.05", "light:0.3") and hash(proto)
    assert EvalProtocol(max_steps=5, perturb=None).perturb == ()


@pytest.mark.parametrize("spec, words", [
    ("fog:0.1", ["unknown family 'fog'", "camera", "object_color"]),
    ("camera", ["needs a magnitude"]),
    ("camera:abc", ["magnitude must be a number in (0, 0.2]", "'abc'"]),
    ("camera:0", ["(0, 0.2]"]),
    ("camera:-0.1", ["(0, 0.2]"]),
    ("camera:nan", ["(0, 0.2]"]),
    ("light:1.5", ["(0, 0.9]"]),
    ("table_color:2", ["(0, 1]"]),
])
def test_a_bad_family_or_magnitude_is_one_line(spec, words):
    with pytest.raises(ValueError) as e:
        P.canonical([spec])
    msg = str(e.value)
    assert "\n" not in msg and spec in msg
    for w in words:
        assert w in msg, (w, msg)
    with pytest.raises(ValueError, match="unknown family"):
        EvalProtocol(max_steps=5, perturb=("fog:1",))


def test_a_family_given_twice_is_refused():
    with pytest.raises(ValueError, match="given twice: camera$"):
        P.canonical(["camera:0.1", "camera:0.05"])


def test_the_perturbation_is_part_of_the_episode_key_and_an_unperturbed_key_is_unchanged():
    from lada.sim.episode import episode_config

    task = get_suite("libero_object")[0]
    base = episode_config("p", task, task.protocol)
    # the key an unperturbed episode had before EvalProtocol.perturb existed (resumed runs keep their records)
    proto = {k: v for k, v in asdict(task.protocol).items() if k != "perturb"}
    extra = {k: v for k, v in sorted(task.extra.items()) if isinstance(v, (str, int, float, bool))}
    blob = json.dumps({"policy": "p", "task": [task.suite, task.task_id, task.name, task.instruction, extra],
                       "protocol": proto}, sort_keys=True, default=str)
    assert base == hashlib.sha256(blob.encode()).hexdigest()[:16]
    cam = episode_config("p", task, replace(task.protocol, perturb=("camera:0.05",)))
    assert cam != base
    assert episode_config("p", task, replace(task.protocol, perturb=("camera:0.1",))) not in (base, cam)


def test_episode_generators_follow_the_episode_identity():
    def draw(*a):
        return P.episode_rng(*a).standard_normal(4)

    np.testing.assert_array_equal(draw("camera", "libero_goal", 3, 0, 7), draw("camera", "libero_goal", 3, 0, 7))
    for other in [("camera", "libero_goal", 3, 1, 7), ("camera", "libero_goal", 4, 0, 7),
                  ("camera", "libero_goal", 3, 0, 8), ("camera", "libero_goal_swap", 3, 0, 7),
                  ("light", "libero_goal", 3, 0, 7)]:
        assert not np.array_equal(draw("camera", "libero_goal", 3, 0, 7), draw(*other)), other


@pytest.fixture(scope="module")
def goal_env():
    e = make_env(get_suite("libero_goal")[1], image_size=64)        # a table scene with fixtures
    yield e
    e.close()


def _reset(env, init):
    np.random.seed(7)                 # LIBERO's reset places the fixtures from numpy's global RNG (as episodes do)
    env.reset(init)


def _frame(env, perturb, init=0, seed=7):
    env.set_perturbation(perturb, seed)
    _reset(env, init)
    return env.render()["agentview"]


def test_physics_is_bit_identical_under_every_perturbation(goal_env):
    """Same actions, with and without all six families: the same flat state after every step
    (rendering in between), while the frames differ."""
    rng = np.random.default_rng(0)
    actions = np.concatenate([rng.uniform(-0.6, 0.6, (30, 6)), np.where(np.arange(30) < 15, -1.0, 1.0)[:, None]], 1)

    def rollout(perturb):
        goal_env.set_perturbation(perturb, 7)
        _reset(goal_env, 2)
        states, frames = [goal_env.get_state()], []
        for k, a in enumerate(actions):
            goal_env.step(a)
            states.append(goal_env.get_state())
            if k % 10 == 0:
                frames.append(goal_env.render()["agentview"])
        return np.stack(states), frames

    s0, f0 = rollout(())
    s1, f1 = rollout(ALL)
    assert np.array_equal(s0, s1)
    assert all(not np.array_equal(a, b) for a, b in zip(f0, f1))
    s2, f2 = rollout(())
    assert np.array_equal(s0, s2) and all(np.array_equal(a, b) for a, b in zip(f0, f2))


@pytest.mark.parametrize("spec", ALL)
def test_each_family_changes_the_frame_and_only_visual_fields(goal_env, spec):
    m = goal_env.sim.model._model
    physics = {f: np.array(getattr(m, f)) for f in ("body_pos", "body_quat", "body_mass", "geom_size", "geom_pos",
                                                     "geom_friction", "dof_damping", "actuator_gear", "opt_timestep")
               if hasattr(m, f)}
    plain = _frame(goal_env, ())
    moved = _frame(goal_env, (spec,))
    assert not np.array_equal(plain, moved), spec
    diff = np.abs(plain.astype(int) - moved.astype(int)).mean()
    assert diff > 0.5, (spec, diff)
    for f, v in physics.items():
        assert np.array_equal(getattr(m, f), v), (spec, f)


def test_same_episode_same_frame_other_episode_other_perturbation(goal_env):
    a = _frame(goal_env, ALL, init=0)
    cam_a = goal_env.sim.model._model.cam_pos.copy()
    b = _frame(goal_env, ALL, init=1)                  # another episode on the same env in between
    cam_b = goal_env.sim.model._model.cam_pos.copy()
    again = _frame(goal_env, ALL, init=0)
    assert np.array_equal(a, again)
    assert not np.array_equal(cam_a, cam_b)
    _frame(goal_env, ALL, init=0, seed=8)
    assert not np.array_equal(goal_env.sim.model._model.cam_pos, cam_a)     # the protocol seed is in the draw
    # unperturbed again: the model's own fields, whatever ran before
    plain = _frame(goal_env, ())
    goal_env.set_perturbation(("light:0.5",), 7)
    _reset(goal_env, 0)
    goal_env.reset_random(3)                            # demonstration scenes are never perturbed
    goal_env.set_perturbation((), 7)
    assert np.array_equal(plain, _frame(goal_env, ()))
    assert not np.array_equal(a, b)


def test_camera_magnitude_is_the_offset_and_rotation_angle(goal_env):
    m = goal_env.sim.model._model
    cam = int(np.flatnonzero([m.camera(i).name == "agentview" for i in range(m.ncam)])[0])
    _frame(goal_env, ())
    pos, quat = m.cam_pos[cam].copy(), m.cam_quat[cam].copy()
    _frame(goal_env, ("camera:0.05", "camera_rot:0.1"))
    assert np.linalg.norm(m.cam_pos[cam] - pos) == pytest.approx(0.05, abs=1e-9)
    assert 2 * np.arccos(min(1.0, abs(float(np.dot(m.cam_quat[cam], quat))))) == pytest.approx(0.1, abs=1e-6)
    light = m.light_dir.copy()
    _frame(goal_env, ("light_dir:0.3",))
    for i in range(m.nlight):
        assert np.arccos(np.clip(np.dot(m.light_dir[i], light[i]), -1, 1)) == pytest.approx(0.3, abs=1e-5)


def test_the_floor_scene_perturbs_the_floor_and_each_object():
    env = make_env(get_suite("libero_object")[0], image_size=64)
    try:
        env.set_perturbation(("table_color:1",), 7)
        scene = env._perturber.scene
        names = [env.sim.model._model.geom(int(g)).name for g in scene.table_geoms]
        assert names == ["floor"]
        assert len(scene.object_geoms) == len(env.raw.objects_dict) and all(len(g) for g in scene.object_geoms)
        before = np.array(env.sim.model._model.geom_rgba)
        _reset(env, 0)
        changed = np.flatnonzero(np.any(env.sim.model._model.geom_rgba != before, axis=1))
        assert list(changed) == list(scene.table_geoms)
    finally:
        env.close()


def test_the_evaluator_applies_and_records_the_perturbation(tmp_path):
    """Through lada.sim.rollout (in process): the records of a perturbed run have another config,
    and its summary's protocol names the perturbation."""
    from lada.sim.records import read_records
    from lada.sim.rollout import ConstantPolicy, evaluate

    task = get_suite("libero_goal")[1]
    common = dict(workers=0, inits=[0], protocol={"max_steps": 8, "image_size": 64})
    plain = evaluate(ConstantPolicy(), [task], out_parquet=tmp_path / "a.parquet", **common)
    common["protocol"] = {**common["protocol"], "perturb": ["light:0.5", "camera:0.05"]}
    moved = evaluate(ConstantPolicy(), [task], out_parquet=tmp_path / "b.parquet", **common)
    ra, rb = read_records(tmp_path / "a.parquet"), read_records(tmp_path / "b.parquet")
    assert len(ra) == len(rb) == 1 and ra[0]["config"] != rb[0]["config"]
    assert json.dumps(moved, default=str).count("camera:0.05") >= 1
    assert "camera:0.05" not in json.dumps(plain, default=str)
