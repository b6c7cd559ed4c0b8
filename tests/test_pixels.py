"""Training and evaluation see the same pixels: one frame size per benchmark (params
``render.image_size``), read by demonstrations and evaluation alike, and for one simulator state the
frame a model trains on (demonstration render -> JPEG -> the loader's decode) matches the frame it is
evaluated on (the evaluator's render -> the model's resize) to within JPEG noise."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pipeline.params import benchmark_of, image_size, load_params, render_options


def test_one_image_size_per_benchmark_in_both_profiles():
    from pathlib import Path

    from pipeline.params import repo_root
    default = load_params()
    paper = load_params(overlay=Path(repo_root()) / "params" / "paper.yaml")
    assert image_size(default, "libero_object") == image_size(default, "libero_10") == 128
    assert image_size(default, "Stack_D0") == image_size(paper, "Coffee_D1") == 84     # Phoenix's 84²
    assert image_size(paper, "libero_goal") == 256                                       # OpenVLA-OFT's 256²
    assert "image_size" not in (default.get("demos") or {})                              # no second source
    assert benchmark_of("libero_90") == "libero" and benchmark_of("ThreePieceAssembly_D1") == "mimicgen"


@pytest.mark.parametrize("bad, match", [({"libero": "big"}, "integer"), ({"libero": 4}, r"\[8, 2048\]"),
                                        ({"robomimic": 84}, "must map"), (128, "must map")])
def test_bad_image_size_params_name_the_key(bad, match):
    with pytest.raises(ValueError, match=match):
        image_size({"render": {"image_size": bad}}, "libero_object")
    with pytest.raises(ValueError, match="neither"):
        benchmark_of("robomimic_lift")


def _demo_frame_vs_eval_input(suite: str, task_id: int) -> float:
    from lada.data.frames import decode_resize
    from lada.sim import demos as D
    from lada.sim.base import get_suite, make_env
    from lada.sim.episode import protocol_env

    params = load_params()
    size, opts = image_size(params, suite), render_options(params)
    task = get_suite(suite)[task_id]
    # the evaluator's env: the task protocol with params' size and render options applied
    proto = dataclasses.replace(task.protocol, image_size=size, **opts)
    ev = protocol_env(task, proto)
    ev.reset(0)
    rng = np.random.default_rng(0)
    for _ in range(12):
        ev.step(np.concatenate([rng.uniform(-0.3, 0.3, 6), [-1.0]]))
    eval_img = ev.render()[proto.camera]
    state = ev.get_state()
    scene = ev.get_scene() if hasattr(ev, "get_scene") else None
    # the demonstrations' env and encoding, as `lada demos` builds them from the same params
    cfg = D.DemoConfig(image_size=size, **opts)
    demo = make_env(task, **cfg.render_options())
    if scene is not None:
        demo.set_scene(scene)
    frame = list(demo.render_state(state).values())[0]
    data, offsets = D._encode(frame[None], cfg.image_encoding, cfg.jpeg_quality)
    model_size = 64                                            # lada-tiny-rn's input
    train = decode_resize(data[offsets[0]:offsets[1]].tobytes(), model_size).float()
    x = torch.from_numpy(eval_img).permute(2, 0, 1)[None].float()
    evalx = F.interpolate(x, size=(model_size, model_size), mode="bilinear", antialias=True,
                          align_corners=False)[0].permute(1, 2, 0)
    assert eval_img.shape == frame.shape == (size, size, 3)
    for e in (ev, demo):
        e.close()
    return float((train - evalx).abs().mean())


@pytest.mark.slow
@pytest.mark.parametrize("suite, task_id", [("libero_object", 0), ("Stack_D0", 0)])
def test_training_frame_matches_evaluation_input_for_the_same_state(suite, task_id):
    # mean |difference| in grey levels at the model's 64 px: JPEG noise only, measured 0.5-0.7 for
    # LIBERO at 128² and 1.26 for Stack_D0 at 84²; demonstrations at 128² evaluated at 84² gave 1.6-2.1
    assert _demo_frame_vs_eval_input(suite, task_id) < 1.5
