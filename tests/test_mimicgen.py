"""The MimicGen family (lada.sim.mimicgen): registry, init states, envs, success checks, experts."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from lada.sim.base import MIMICGEN_VARIANTS, get_suite, make_env, make_expert  # noqa: E402
from lada.sim.mimicgen import VARIANTS, load_init_states, sample_init_states, write_init_states  # noqa: E402

INSTRUCTIONS = {
    "Coffee": "make coffee",
    "Stack": "stack the red block on top of the green block",
    "StackThree": "stack the blocks in the order of blue, red, and green from top to bottom",
    "Threading": "insert the needle into the needle hole",
    "ThreePieceAssembly": "stack the three pieces",
}


def test_registry_and_protocol():
    for v in MIMICGEN_VARIANTS:
        (task,) = get_suite(v)
        fam = VARIANTS[v].family
        assert task.instruction == INSTRUCTIONS[fam]
        assert task.num_inits == 50
        p = task.protocol
        assert (p.max_steps, p.action_chunk, p.image_size, p.num_wait_steps) == (500, 4, 84, 0)
        assert p.camera == ("agentview_full" if v in ("Stack_D1", "StackThree_D1") else "agentview")
        assert task.extra["demo_horizon"] == (500 if fam == "ThreePieceAssembly" else 400)


def test_init_states_are_seeded_and_shipped(tmp_path):
    a = write_init_states("Stack_D0", 20, 3, tmp_path / "a.npz")
    b = write_init_states("Stack_D0", 20, 3, tmp_path / "b.npz")
    c = write_init_states("Stack_D0", 20, 4, tmp_path / "c.npz")
    la, lb, lc = (load_init_states("Stack_D0", p) for p in (a, b, c))
    assert all(np.array_equal(la[k], lb[k]) for k in la)
    assert not np.allclose(la["pose__cubeA"], lc["pose__cubeA"])
    for v in MIMICGEN_VARIANTS:          # the shipped files are exactly the seed-0 draw
        shipped, fresh = load_init_states(v), sample_init_states(v, 50, 0)
        assert set(fresh) == set(shipped)
        assert all(np.array_equal(shipped[k], fresh[k]) for k in fresh), v
    with pytest.raises(ValueError, match="Stack_D1"):
        load_init_states("Stack_D1", a)


def test_objects_do_not_overlap():
    for v, spec in VARIANTS.items():
        s = load_init_states(v)
        xy = np.stack([s[f"pose__{p.name}"][:, :2] for p in spec.placements], 1)     # (N, K, 2)
        r = np.array([p.radius for p in spec.placements])
        d = np.linalg.norm(xy[:, :, None] - xy[:, None], axis=-1) + np.eye(len(r)) * 10
        assert np.all(d >= r[:, None] + r[None] - 1e-9), v


@pytest.mark.parametrize("fam,obj", [("Stack", "cubeA"), ("StackThree", "cubeC"), ("Coffee", "machine"),
                                     ("Coffee", "pod"), ("ThreePieceAssembly", "base")])
def test_d1_samples_outside_d0(fam, obj):
    p0 = next(p for p in VARIANTS[f"{fam}_D0"].placements if p.name == obj)
    d0, d1 = load_init_states(f"{fam}_D0")[f"pose__{obj}"], load_init_states(f"{fam}_D1")[f"pose__{obj}"]
    inside = lambda s: (s[:, 0] >= p0.x[0] - 1e-9) & (s[:, 0] <= p0.x[1] + 1e-9) & (s[:, 1] >= p0.y[0] - 1e-9) & (s[:, 1] <= p0.y[1] + 1e-9)
    assert inside(d0).all()
    assert (~inside(d1)).mean() > 0.3


def test_panda_init_qpos_matches_robosuite():
    from robosuite.models.robots import Panda

    from lada.sim.mimicgen.variants import PANDA_INIT_QPOS

    np.testing.assert_allclose(Panda().init_qpos, PANDA_INIT_QPOS)


@pytest.fixture(scope="module")
def envs():
    made = {}
    yield lambda v: made.setdefault(v, make_env(get_suite(v)[0]))
    for e in made.values():
        e.close()


@pytest.mark.parametrize("variant", MIMICGEN_VARIANTS)
def test_env_builds_resets_renders_steps(envs, variant):
    env = envs(variant)
    init = load_init_states(variant)
    env.reset(7)
    s1 = env.get_state()
    for p in env.spec.placements:          # object poses come from the init file
        np.testing.assert_allclose(env.raw.body_pos(p.name)[:2] - env.raw.table_offset[:2],
                                   init[f"pose__{p.name}"][7, :2], atol=1e-6)
    assert not env.success()
    frames = env.render()
    img = frames[env.task.protocol.camera]
    assert img.shape == (84, 84, 3) and img.dtype == np.uint8 and img.std() > 5
    for _ in range(3):
        assert env.step(np.array([0.2, 0, 0, 0, 0, 0, -1.0])) is False
    assert np.abs(env.get_state() - s1).max() > 1e-4
    env.reset(7)
    np.testing.assert_array_equal(env.get_state(), s1)
    env.reset(8)
    assert np.abs(env.get_state() - s1).max() > 1e-3


def test_record_then_render_matches(envs):
    env = envs("ThreePieceAssembly_D1")
    env.reset(0)
    for _ in range(5):
        env.step(np.array([0.5, -0.3, -0.2, 0, 0, 0.1, 1.0]))
    state, live = env.get_state(), env.render()["agentview"]
    env.step(np.array([0.5, 0.5, 0, 0, 0, 0, -1.0]))
    env.set_state(state)
    np.testing.assert_array_equal(env.render()["agentview"], live)


def _set_free(env, name, pos, yaw):
    a, b = env.qpos_addr[name]
    env.sim.data.qpos[a:b] = np.r_[pos, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]


def _solved_flags(env, configure):
    env.reset(0)
    configure(env.raw)
    env.sim.forward()
    return env.success()


def test_success_stack_and_stack_three(envs):
    def stack(top, bottom, dz):
        return lambda r: _set_free(r, top, r.body_pos(bottom) + [0, 0, dz], 0.3)

    env = envs("Stack_D0")
    assert _solved_flags(env, stack("cubeA", "cubeB", 0.0449))
    assert not _solved_flags(env, stack("cubeA", "cubeB", 0.08))           # hovering, not touching
    assert not _solved_flags(env, stack("cubeB", "cubeA", 0.0449))         # wrong order
    env3 = envs("StackThree_D0")

    def both(r):
        stack("cubeA", "cubeB", 0.0449)(r)
        r.sim.forward()
        stack("cubeC", "cubeA", 0.0399)(r)

    assert _solved_flags(env3, both)
    assert not _solved_flags(env3, stack("cubeA", "cubeB", 0.0449))


def test_success_coffee(envs):
    from lada.sim.mimicgen import assets

    env = envs("Coffee_D1")

    def pod_in(lid):
        def f(r):
            _set_free(r, "pod", r.site_pos("machine", "holder") + [0, 0, 0.0005], 0.0)
            r.sim.data.qpos[r.lid_qpos] = lid
        return f

    assert _solved_flags(env, pod_in(0.0))
    assert not _solved_flags(env, pod_in(assets.LID_OPEN))
    assert not _solved_flags(env, lambda r: r.sim.data.qpos.__setitem__(r.lid_qpos, 0.0))   # lid shut, pod outside


def test_success_threading(envs):
    from lada.sim.mimicgen import assets

    env = envs("Threading_D0")

    def needle(past, lift):
        def f(r):
            c, axis = r.ring()
            u = -axis
            p = c + past * u - assets.NEEDLE_TIP[0] * u - [0, 0, assets.NEEDLE_TIP[2] - lift]
            _set_free(r, "needle", p, np.arctan2(u[1], u[0]))
        return f

    assert _solved_flags(env, needle(0.03, 0.0))
    assert not _solved_flags(env, needle(-0.01, 0.0))      # tip short of the ring
    assert not _solved_flags(env, needle(0.03, 0.03))      # passes above the hole


def test_success_three_piece_assembly(envs):
    env = envs("ThreePieceAssembly_D0")

    def seat(with_top, dxy=0.0):
        def f(r):
            _set_free(r, "piece1", r.site_pos("base", "seat") + [dxy, 0, 0.0005], np.pi / 2)
            r.sim.forward()
            if with_top:
                _set_free(r, "piece2", r.site_pos("piece1", "seat") + [0, 0, 0.0005], np.pi / 2)
        return f

    assert _solved_flags(env, seat(True))
    assert not _solved_flags(env, seat(False))
    assert not _solved_flags(env, seat(True, dxy=0.1))


@pytest.mark.slow
@pytest.mark.parametrize("variant", MIMICGEN_VARIANTS)
def test_expert_solves_fixed_init(variant):
    from lada.sim.mimicgen.report import run_expert

    (task,) = get_suite(variant)
    env, expert = make_env(task), make_expert(task)
    try:
        ok, steps = run_expert(env, expert, 0, task.extra["demo_horizon"])
    finally:
        env.close()
    assert ok, f"{variant}: expert failed on init 0 within {steps} steps"


def test_reset_random_draws_fresh_scenes(envs):
    env = envs("Stack_D1")
    env.reset_random(0)
    a = env.get_state()
    env.reset_random(0)
    np.testing.assert_array_equal(env.get_state(), a)
    env.reset_random(1)
    assert np.abs(env.get_state() - a).max() > 1e-3
    cube = env.raw.body_pos("cubeA")[:2] - env.raw.table_offset[:2]
    evals = load_init_states("Stack_D1")["pose__cubeA"][:, :2]
    assert np.linalg.norm(evals - cube, axis=1).min() > 1e-6      # not one of the evaluation scenes


@pytest.mark.parametrize("variant", ["Coffee_D0", "Stack_D0", "Threading_D0", "ThreePieceAssembly_D0"])
def test_every_object_is_drawn_and_no_collision_geom_is(envs, variant):
    """Frames show the visual geoms (group 1) only, as robosuite's cameras do; our own assets are
    drawn through their visual copies (a group-0-only asset would vanish from every frame)."""
    import mujoco

    from lada.sim.render import scene_option

    env = envs(variant)
    env.reset(0)
    m, d = env.sim.model._model, env.sim.data._data
    r = mujoco.Renderer(m, 128, 128)
    r.enable_segmentation_rendering()
    r.update_scene(d, camera=env.task.protocol.camera, scene_option=scene_option())
    seg = r.render()
    r.close()
    ids = np.unique(seg[..., 0][seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)])
    assert len(ids) > 0 and (m.geom_group[ids] == 1).all()
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(i)) or "" for i in ids]
    for p in env.spec.placements:
        assert any(n.startswith(f"{p.name}_") for n in names), f"{variant}: {p.name} not drawn"
