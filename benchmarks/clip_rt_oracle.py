"""CLIP-RT*'s vocabulary oracle: can its language motions express Table 1's tasks?

The scripted expert (privileged state, closed loop) runs on Table 1's tasks (params.yaml
``eval.libero.tasks``) twice on the same official init states: once as it is, once with every
action passed through CLIP-RT*'s vocabulary (``encode`` -> ``decode``: each axis's nearest fitted
magnitude, the absolute gripper command) before the env steps it. The vocabulary is fitted as a
fine-tuning run fits it (:func:`lada.baselines.clip_rt.fit_vocabulary` over the no-op-free
actions), here from expert demonstrations on fresh demonstration scenes (``reset_random(seed + i)``,
as ``lada demos`` records them; never the evaluation init states) of the same tasks. A learned
CLIP-RT* can at best reach the oracle's success: it says whether the vocabulary is the bottleneck.

    MUJOCO_GL=egl .venv/bin/python benchmarks/clip_rt_oracle.py [--inits 0-4] [--fit-demos 5] [--per-sign 3]

Prints one line per task and a JSON summary (``--out`` writes it too).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parents[1]


def _ranges(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def table1_tasks() -> list[Any]:
    import yaml

    from lada.sim.base import get_suite
    tasks = yaml.safe_load((ROOT / "params.yaml").read_text())["eval"]["libero"]["tasks"]
    return [get_suite(s)[t] for s, ts in tasks.items() for t in ts]


def episode(env: Any, task: Any, transform: Callable[[np.ndarray], np.ndarray] | None,
            max_steps: int) -> tuple[bool, int, np.ndarray]:
    """One closed-loop expert episode from the env's current reset -> (success, steps, (T, 7) the
    OSC actions the expert asked for). ``transform`` maps the expert's OSC action to the one stepped."""
    from lada.sim.base import make_expert
    wait = np.asarray(task.protocol.wait_action, dtype=np.float64)
    for _ in range(task.protocol.num_wait_steps):
        env.step(wait)
    expert = make_expert(task)
    expert.reset(env)
    asked = []
    for t in range(max_steps):
        a = np.asarray(expert.act(env), dtype=np.float64)
        asked.append(a)
        if env.step(a if transform is None else transform(a)):
            return True, t + 1, np.stack(asked)
    return False, max_steps, np.stack(asked)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--inits", default="0-4", help="official init states evaluated per task")
    ap.add_argument("--fit-demos", type=int, default=5, help="demonstration scenes per task the vocabulary is fitted on")
    ap.add_argument("--per-sign", type=int, default=None, help="k-means magnitudes per sign (default: the module's)")
    ap.add_argument("--seed", type=int, default=1000, help="demonstration scenes use seed + i (lada demos' default)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    from lada.actions import canonical_to_osc, osc_to_canonical
    from lada.baselines import clip_rt as C
    from lada.data.frames import prev_gripper
    from lada.sim.base import make_env
    from lada.sim.demos import horizon

    inits = _ranges(args.inits)
    per_sign = args.per_sign or C.MAGNITUDES_PER_SIGN
    tasks = table1_tasks()
    envs = {t.name: make_env(t) for t in tasks}
    t0 = time.perf_counter()

    # 1. fit: expert demonstrations on fresh scenes, canonical units, OFT's no-ops dropped
    fit = []
    for task in tasks:
        env = envs[task.name]
        for i in range(args.fit_demos):
            env.reset_random(args.seed + i)
            ok, _, asked = episode(env, task, None, horizon(task))
            if ok:
                c = osc_to_canonical(asked)
                fit.append(c[~C.is_noop(c, prev_gripper(c, np.arange(len(c))))])
    vocab = C.fit_vocabulary(np.concatenate(fit), per_sign)
    print(f"vocabulary: {vocab.size} phrases {vocab.sizes} from {sum(map(len, fit))} frames "
          f"of {len(fit)} demonstrations ({time.perf_counter() - t0:.0f} s)", flush=True)

    def through_vocabulary(a: np.ndarray) -> np.ndarray:
        c = osc_to_canonical(a[None])
        return canonical_to_osc(vocab.decode(vocab.encode(c)))[0].astype(np.float64)

    # 2. the expert and the expert through the vocabulary on the same official init states
    rows = []
    for task in tasks:
        env = envs[task.name]
        row: dict[str, Any] = {"task": task.name, "suite": task.suite, "task_id": task.task_id, "inits": inits}
        for name, fn in (("expert", None), ("oracle", through_vocabulary)):
            res = []
            for i in inits:
                env.reset(i)
                try:
                    res.append(episode(env, task, fn, task.protocol.max_steps)[:2])
                except Exception as e:           # an unstable episode is a failure, as in lada demos
                    print(f"  {task.name} init {i} {name}: {type(e).__name__}: {e}")
                    res.append((False, task.protocol.max_steps))
            row[name] = {"success": int(sum(ok for ok, _ in res)), "episodes": len(res),
                         "steps": [int(s) for _, s in res]}
        rows.append(row)
        print(f"{task.suite} {task.task_id}: expert {row['expert']['success']}/{len(inits)} "
              f"(steps {row['expert']['steps']}), through the vocabulary {row['oracle']['success']}/{len(inits)} "
              f"(steps {row['oracle']['steps']})", flush=True)
    for env in envs.values():
        env.close()
    expert, oracle = (sum(r[k]["success"] for r in rows) for k in ("expert", "oracle"))
    summary = {"vocabulary": vocab.to_dict(), "phrases": vocab.phrases, "per_sign": per_sign,
               "fit_demos": args.fit_demos, "fit_frames": int(sum(map(len, fit))), "tasks": rows,
               "expert_success": expert, "oracle_success": oracle, "episodes": len(rows) * len(inits),
               "oracle_over_expert": oracle / expert if expert else None,
               "seconds": round(time.perf_counter() - t0, 1)}
    print(f"total: expert {expert}/{summary['episodes']}, through the vocabulary {oracle}/{summary['episodes']} "
          f"(ratio {summary['oracle_over_expert']}); {summary['seconds']} s")
    print(json.dumps({k: v for k, v in summary.items() if k not in ("vocabulary", "phrases")}))
    if args.out:
        Path(args.out).write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
