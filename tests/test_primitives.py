import time

import numpy as np
import pytest

from lada.primitives import Primitives, PrimitiveSpec, compose, decompose, describe


def test_describe_known_actions():
    spec = PrimitiveSpec()
    a = np.array([
        [0.02, 0.0, 0.0, 0.0, 0.0, np.radians(5), 1.0],     # +x 0.02 m, +z 5 deg, close
        [0.0, -0.01, 0.0, 0.0, 0.0, 0.0, 0.0],              # -y 0.01 m, no rotation, open
        [0.0005, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],             # inside the dead zones
        [0.0, 0.0, -0.005, np.radians(-9.5), 0.0, 0.0, 1.0],
    ])
    assert describe(decompose(a, spec), spec) == [
        "move 0.02 meters along +x, rotate 5 degrees around +z, close the gripper",
        "move 0.01 meters along -y, no rotation, open the gripper",
        "no translation, no rotation, open the gripper",
        "move 0.005 meters along -z, rotate 9.5 degrees around -x, close the gripper",
    ]


def test_ids_and_vocab_sizes():
    spec = PrimitiveSpec()
    assert spec.n_translation == 1 + 6 * 5 and spec.n_rotation == 1 + 6 * 5 and spec.n_gripper == 2
    g26 = PrimitiveSpec(translation_scheme="grid26")
    assert g26.n_translation == 1 + 26 * 5
    assert len(set(g26.vocab("translation"))) == g26.n_translation
    p = decompose(np.array([[0.02, 0.02, 0.0, 0, 0, 0, 0], [0.02, 0.002, 0.0, 0, 0, 0, 0]]), g26)
    words = describe(p, g26)
    assert "along +x+y" in words[0] and "along +x," in words[1]


@pytest.mark.parametrize("scheme", ["axes6", "grid26"])
def test_round_trip_within_half_a_bin(scheme, actions_factory):
    spec = PrimitiveSpec(translation_scheme=scheme, rotation_scheme=scheme)
    a = actions_factory(5000, seed=1, scale_t=0.045, scale_r=np.radians(28))
    p = decompose(a, spec)
    b = compose(p, spec).astype(np.float64)
    # idempotent: the composed action decomposes to the same primitives
    q = decompose(b, spec)
    for x, y in zip(p, q):
        np.testing.assert_array_equal(x, y)
    # along the chosen direction the distance is within half of its bin's width
    for sl, dz, edges, unit in ((slice(0, 3), spec.translation_deadzone, spec.translation_edges, 1.0),
                                (slice(3, 6), spec.rotation_deadzone, spec.rotation_edges, np.degrees(1.0))):
        va, vb = a[:, sl] * unit, b[:, sl] * unit
        nb = np.linalg.norm(vb, axis=1)
        moving = nb > 0
        u = vb[moving] / nb[moving, None]
        proj = np.einsum("nk,nk->n", va[moving], u)
        lo = np.asarray((dz,) + edges[:-1])
        widths = np.asarray(edges) - lo
        k = np.searchsorted(np.asarray(edges), proj, side="right").clip(max=len(edges) - 1)
        inside = proj < edges[-1]
        assert np.all(np.abs(proj - nb[moving])[inside] <= widths[k][inside] / 2 + 1e-9)
    np.testing.assert_array_equal(b[:, 6], a[:, 6])


def test_actions_on_a_scheme_direction_round_trip_exactly_within_half_bin():
    spec = PrimitiveSpec()
    rng = np.random.default_rng(3)
    a = np.zeros((600, 7))
    axis = rng.integers(0, 3, 600)
    a[np.arange(600), axis] = rng.uniform(-0.049, 0.049, 600)
    b = compose(decompose(a, spec), spec)
    err = np.abs(b[:, :3] - a[:, :3]).max(axis=1)
    widths = np.diff((spec.translation_deadzone,) + spec.translation_edges)
    assert np.all((err <= widths.max() / 2 + 1e-7) | (np.abs(a[:, :3]).max(1) < spec.translation_deadzone))


def test_bad_input_names_the_row():
    a = np.zeros((5, 7))
    a[3, 2] = np.nan
    with pytest.raises(ValueError, match="row 3"):
        decompose(a)
    a[3, 2] = 0
    a[1, 0] = np.inf
    with pytest.raises(ValueError, match="row 1"):
        decompose(a)
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        decompose(np.zeros((4, 6)))
    with pytest.raises(ValueError, match="ids must be"):
        compose(Primitives(np.array([999]), np.array([0]), np.array([0])))


def test_spec_from_params_validates():
    spec = PrimitiveSpec.from_params({"translation_edges": [0.01, 0.02], "translation_deadzone": 0.001})
    assert spec.translation_edges == (0.01, 0.02) and PrimitiveSpec.from_params(spec.to_dict()) == spec
    with pytest.raises(ValueError, match="unknown"):
        PrimitiveSpec.from_params({"bogus": 1})
    with pytest.raises(ValueError, match="deadzone"):
        PrimitiveSpec(translation_edges=(0.02, 0.01))
    with pytest.raises(ValueError, match="scheme"):
        PrimitiveSpec(rotation_scheme="axes12")


def test_deterministic_and_fast(actions_factory):
    a = actions_factory(1_000_000, seed=2)
    t0 = time.perf_counter()
    p = decompose(a)
    assert time.perf_counter() - t0 < 5.0      # generous bound for a loaded CI core; benchmark has the figure
    q = decompose(a.copy())
    assert all(np.array_equal(x, y) for x, y in zip(p, q))
    assert p.translation.dtype == np.int16 and p.translation.shape == (1_000_000,)
