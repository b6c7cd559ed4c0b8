"""The render path's process-level contract: a process that has rendered can still build a policy."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import mujoco
    from lada.sim.render import RenderConfig, SceneRenderer
    m = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><light pos='0 0 1'/><camera name='agentview' pos='0 -0.5 0.3'"
        " xyaxes='1 0 0 0 0.5 1'/><geom type='box' size='.1 .1 .1' rgba='1 0 0 1' group='1'/></worldbody></mujoco>")
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    frame = SceneRenderer(m, RenderConfig(image_size=32)).render(d)["agentview"]
    assert frame.shape == (32, 32, 3) and frame.max() > 0, frame.shape
    import torchvision.ops  # imports torch._dynamo -> triton: segfaulted after an EGL render
    print("ok", frame.shape)
""")


def test_policy_imports_after_an_egl_render_do_not_crash():
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, f"rc={r.returncode}\n{r.stdout}\n{r.stderr[-3000:]}"
    assert "ok (32, 32, 3)" in r.stdout


def test_render_options_reach_the_framebuffer_and_the_eval_protocol():
    """multisample=False zeroes the model's MSAA samples before the context is made, and the
    params `render` section becomes protocol overrides that the env cache builds envs with."""
    import mujoco

    from lada.sim.render import RenderConfig, SceneRenderer
    from pipeline.params import render_options

    xml = ("<mujoco><visual><quality offsamples='4'/></visual><worldbody><light pos='0 0 1'/>"
           "<camera name='agentview' pos='0 -0.5 0.3' xyaxes='1 0 0 0 0.5 1'/>"
           "<geom type='box' size='.1 .1 .1' euler='0 0 30' group='1'/></worldbody></mujoco>")
    frames = {}
    for ms in (True, False):
        m = mujoco.MjModel.from_xml_string(xml)
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        r = SceneRenderer(m, RenderConfig(image_size=32, multisample=ms))
        frames[ms] = r.render(d)["agentview"].astype(int)
        r.close()
        assert m.vis.quality.offsamples == (4 if ms else 0)
    assert (frames[True] != frames[False]).any()          # anti-aliased edges differ
    assert render_options({"render": {"reflections": False, "multisample": 0}}) == \
        {"reflections": False, "multisample": False}
    assert render_options({}) == {}
    import pytest
    with pytest.raises(ValueError, match="shadow"):
        render_options({"render": {"shadow": False}})
