"""Record-then-render demonstrations: saved states -> frames -> RLDS, resumable."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from lada.sim import demos as D  # noqa: E402
from lada.sim.base import get_suite, make_env  # noqa: E402


def test_encoded_frames_round_trip_byte_exact_with_png():
    from lada.data.rlds import decode_image

    frames = np.random.default_rng(0).integers(0, 255, size=(3, 16, 16, 3), dtype=np.uint8)
    data, offsets = D._encode(frames, "png", 95)
    assert offsets.shape == (4,) and data.dtype == np.uint8
    decoded = np.stack([decode_image(b) for b in D._split(data, offsets)])
    assert np.array_equal(decoded, frames)


def test_config_validates():
    with pytest.raises(ValueError, match="frame_stride"):
        D.DemoConfig(frame_stride=0)
    with pytest.raises(ValueError, match="image_encoding"):
        D.DemoConfig(image_encoding="webp")


def test_frames_of_other_render_options_are_never_reused(tmp_path):
    """A resumed run finds its frames by path; every pixel-changing option is part of that path."""
    task = get_suite("Stack_D0")[0]
    base = D.DemoConfig()
    paths = {D.frames_path(tmp_path, task, 3, base)}
    for change in ({"image_size": 96}, {"reflections": False}, {"shadows": False}, {"multisample": False},
                   {"wrist": True}, {"frame_stride": 2}):
        paths.add(D.frames_path(tmp_path, task, 3, D.DemoConfig(**change)))
    assert len(paths) == 7
    # options that do not change pixels share the frames
    assert D.frames_path(tmp_path, task, 3, D.DemoConfig(workers=0, per_task=5)) == D.frames_path(tmp_path, task, 3, base)


def test_resume_keeps_states_only_from_the_same_code_and_options(tmp_path):
    cfg = D.DemoConfig()
    kept = tmp_path / "states" / "t" / "000.npz"
    kept.parent.mkdir(parents=True)
    kept.write_bytes(b"x")
    D._check_resume(tmp_path, cfg)                     # no fingerprint: unknown provenance, start over
    assert not kept.exists()
    kept.parent.mkdir(parents=True)
    kept.write_bytes(b"x")
    D._check_resume(tmp_path, cfg)                     # same code and options: resume
    assert kept.exists()
    D._check_resume(tmp_path, D.DemoConfig(seed=5))    # other recording seed: start over
    assert not kept.exists() and (tmp_path / "states" / "fingerprint.json").exists()


def test_dvc_demos_deps_are_exactly_the_recording_sources():
    """`demos@*` re-run when, and only when, a module a recording uses changes: the dvc.yaml deps
    under lada/sim cover the same .py files as the resume fingerprint, and not the evaluator."""
    from pathlib import Path

    import yaml

    root = Path(__file__).resolve().parents[1]
    deps = yaml.safe_load((root / "dvc.yaml").read_text())["stages"]["demos"]["do"]["deps"]
    covered = set()
    for d in deps:
        path = root / d
        if d.startswith("lada/sim"):
            covered |= set(path.rglob("*.py")) if path.is_dir() else {path}
    assert covered == {f.resolve() for f in D.recording_sources()}
    assert not any(f.name == "rollout.py" for f in covered)


def test_cli_index_lists():
    from pipeline.stages.demos import _ids

    assert _ids("0-3,7") == [0, 1, 2, 3, 7] and _ids(None) is None


def test_saved_states_render_into_rlds_exactly(tmp_path):
    """A recorded trajectory (states + actions) becomes RLDS whose frames equal the env's own renders."""
    from lada.data.rlds import read_episodes

    task = get_suite("libero_object")[0]
    env = make_env(task)
    env.reset_random(D.DemoConfig().seed)
    rng = np.random.default_rng(1)
    states, robot, actions = [], [], []
    for _ in range(6):
        states.append(env.get_state())
        robot.append(env.robot_state())
        actions.append(rng.uniform(-1, 1, 7).astype(np.float32))
        env.step(actions[-1])
    D._save_npz(D.state_path(tmp_path, task, 0), states=np.stack(states), robot_state=np.stack(robot),
                actions=np.stack(actions), scene=env.get_scene(), seed=np.int64(0), instruction=np.array(task.instruction))
    D._save_json(D.state_path(tmp_path, task, 1).with_suffix(".failed.json"), {"reason": "test"})
    cfg = D.DemoConfig(per_task=2, workers=0, image_encoding="png", frame_stride=2)
    D._save_json(tmp_path / "states" / "fingerprint.json", D.recording_fingerprint(cfg))  # "recorded by this code"
    calls = []
    stats = D.generate("libero_object", tmp_path, cfg, [0], progress=lambda s, r: calls.append(s))
    assert calls == ["render"]                         # nothing to record: both episodes already accounted
    assert stats["episodes"] == 1 and stats["failed"] == 1 and stats["steps"] == 3
    (ep,) = list(read_episodes(tmp_path / "libero_object" / "1.0.0"))
    expected = np.stack([env.render_state(s)["agentview"] for s in states[::2]])
    assert np.array_equal(ep["steps/observation/image"], expected)
    assert np.array_equal(ep["steps/action"], np.stack(actions)[::2])
    assert np.allclose(ep["steps/observation/state"], np.stack(robot)[::2])
    assert ep["steps/language_instruction"][0] == task.instruction.encode() or \
        ep["steps/language_instruction"][0] == task.instruction
    calls.clear()
    D.generate("libero_object", tmp_path, cfg, [0], progress=lambda s, r: calls.append(s))
    assert calls == []                                 # resumed: nothing redone
    env.close()


@pytest.mark.slow
def test_generate_records_expert_demo_end_to_end(tmp_path):
    from lada.data.rlds import read_episodes

    cfg = D.DemoConfig(per_task=1, workers=0, frame_stride=4)
    stats = D.generate("libero_object", tmp_path, cfg, [1])
    assert stats["episodes"] == 1 and stats["failed"] == 0
    (ep,) = list(read_episodes(tmp_path / "libero_object" / "1.0.0"))
    T = ep["steps/action"].shape[0]
    assert ep["steps/observation/image"].shape == (T, 128, 128, 3) and ep["steps/is_last"][-1]
