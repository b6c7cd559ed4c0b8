"""Physics and render-on-query speed of each MimicGen family beside robosuite's own ``Stack`` env.

Run: MUJOCO_GL=egl .venv/bin/python benchmarks/mimicgen.py [--steps 80]

Both measurements use the same random OSC_POSE actions. "physics" = control steps/s with no
rendering; "render-on-query" = control steps/s rendering one 84x84 agentview frame per action
chunk of 4 (the evaluation protocol), through the same :class:`lada.sim.render.SceneRenderer` for
every env. robosuite's Stack is measured before and after the families (the machine is shared, so
its mean is the baseline); ratio = family / Stack (the issue's target is >= 0.8).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

FAMILY_VARIANTS = ["Stack_D0", "StackThree_D0", "Coffee_D0", "Threading_D0", "ThreePieceAssembly_D0"]
CHUNK = 4


def _time(step, render, actions: np.ndarray) -> tuple[float, float]:
    t0 = time.perf_counter()
    for a in actions:
        step(a)
    phys = len(actions) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for k, a in enumerate(actions):
        if k % CHUNK == 0:
            render()
        step(a)
    return phys, len(actions) / (time.perf_counter() - t0)


def robosuite_stack(actions: np.ndarray) -> tuple[float, float]:
    from lada.sim.render import RenderConfig, SceneRenderer

    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        import robosuite as suite
        from robosuite.controllers import load_controller_config

        env = suite.make("Stack", robots="Panda", controller_configs=load_controller_config(default_controller="OSC_POSE"),
                         use_camera_obs=False, has_renderer=False, has_offscreen_renderer=False, hard_reset=False,
                         control_freq=20, horizon=100_000, ignore_done=True)
    env.reset()
    r = SceneRenderer(env.sim.model._model, RenderConfig(image_size=84))

    def render() -> None:
        env.sim.forward()
        r.render(env.sim.data._data)

    render()                                  # GL context start-up outside the timing
    out = _time(env.step, render, actions)
    r.close()
    env.close()
    return out


def family(variant: str, actions: np.ndarray) -> tuple[float, float]:
    from lada.sim.base import get_suite, make_env

    env = make_env(get_suite(variant)[0])
    env.reset(0)
    env.render()
    out = _time(env.step, env.render, actions)
    env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=80)
    args = ap.parse_args()
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, (args.steps, 7))
    base = [robosuite_stack(actions)]
    rows = [(v, family(v, actions)) for v in FAMILY_VARIANTS]
    base.append(robosuite_stack(actions))
    bp, br = np.mean([b[0] for b in base]), np.mean([b[1] for b in base])
    print(f"robosuite Stack: physics {bp:.1f} steps/s (runs {base[0][0]:.1f}, {base[1][0]:.1f}); "
          f"render-on-query {br:.1f} steps/s (runs {base[0][1]:.1f}, {base[1][1]:.1f})")
    print("| family (variant) | physics steps/s | ratio | render-on-query steps/s | ratio |")
    print("|---|---|---|---|---|")
    for v, (p, r) in rows:
        print(f"| {v} | {p:.1f} | {p / bp:.2f} | {r:.1f} | {r / br:.2f} |")


if __name__ == "__main__":
    main()
