"""CPU render time per frame for each render option set, measured in one run (MUJOCO_GL=egl).

The options (``lada.sim.render.RenderConfig``) change pixels, so demonstrations and evaluation must
share them (params ``render``). This prints, per task, the median milliseconds per frame of
:class:`SceneRenderer` with reflections and multisampling on/off, the speed-up over the robosuite
defaults (both on), and the mean absolute pixel difference from the defaults' frame.

    MUJOCO_GL=egl .venv/bin/python benchmarks/render.py [--suites libero_goal Stack_D0] [--frames 20]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

OPTION_SETS = [
    {"reflections": True, "multisample": True},     # robosuite's defaults (the paper profile)
    {"reflections": True, "multisample": False},
    {"reflections": False, "multisample": True},
    {"reflections": False, "multisample": False},   # the default profile
]


def time_frames(env, options: dict, size: int, frames: int) -> tuple[float, np.ndarray]:
    """Median seconds per frame (after 3 warm-up frames) and the last frame, for one option set."""
    from lada.sim.render import RenderConfig, SceneRenderer

    model, data = env.sim.model._model, env.sim.data._data
    offsamples = model.vis.quality.offsamples
    renderer = SceneRenderer(model, RenderConfig(image_size=size, **options))
    times = []
    for _ in range(frames + 3):
        t0 = time.perf_counter()
        frame = renderer.render(data)["agentview"]
        times.append(time.perf_counter() - t0)
    renderer.close()
    model.vis.quality.offsamples = offsamples        # multisample=False set it to 0 on the model
    return float(np.median(times[3:])), frame


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--suites", nargs="+", default=["libero_goal", "Stack_D0"])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--size", type=int, default=128)
    args = ap.parse_args()
    from lada.sim.base import get_suite, make_env

    out = {}
    for suite in args.suites:
        task = get_suite(suite)[0]
        env = make_env(task, image_size=args.size)
        env.reset(0)
        rows, ref = [], None
        for opts in OPTION_SETS:
            sec, frame = time_frames(env, opts, args.size, args.frames)
            ref = frame.astype(np.float64) if ref is None else ref
            rows.append({**opts, "ms_per_frame": round(1000 * sec, 1),
                         "pixel_mad_vs_default": round(float(np.abs(frame - ref).mean()), 2)})
        base = rows[0]["ms_per_frame"]
        for r in rows:
            r["speedup"] = round(base / r["ms_per_frame"], 2)
            print(f"{suite:14s} reflections={r['reflections']!s:5s} multisample={r['multisample']!s:5s} "
                  f"{r['ms_per_frame']:7.1f} ms/frame  x{r['speedup']:.2f}  pixel MAD {r['pixel_mad_vs_default']}")
        env.close()
        out[suite] = rows
    print(json.dumps(out))


if __name__ == "__main__":
    main()
