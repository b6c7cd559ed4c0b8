"""What a policy does where it fails: the object it moves, per episode, on one LIBERO task.

    python scripts/what_moved.py --checkpoint models/finetune/lada-libero/model.pt \
        --suite libero_goal --instruction "put the wine bottle on top of the cabinet" --inits 0-19

Rolls the checkpoint out through the evaluator's own episode loop (lada.sim.episode.run_episode,
with the params ``render`` options and the benchmark's frame size, so the episodes are the
evaluation's: the same init states, the same outcomes) and, after each episode, compares every
movable object's position with where it started. Prints one line an episode (success, the object
displaced most and by how much, whether it ends lifted, and the object nearest the fingers), then
how often each object was the one moved. The generalization study's zeros (issue 41) read through
it: "does not transfer" and "goes to the wrong object" are different failures.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MOVED_M = 0.03          # an object displaced less than this is "not moved" (3 cm)
LIFTED_M = 0.03         # ... and one whose height rose more than this at the end is "lifted"


def _inits(spec: str) -> list[int]:
    out: list[int] = []
    for part in spec.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def positions(env) -> dict[str, np.ndarray]:
    """Each movable object's root-body position (world, m), by object name. ``mj_forward`` first:
    restoring an init state sets qpos only, and the body positions are derived from it."""
    env.sim.forward()
    data = env.sim.data
    return {name: np.array(data.body_xpos[env.sim.model.body_name2id(obj.root_body)])
            for name, obj in env.raw.objects_dict.items()}


def fingers(env) -> np.ndarray:
    site = env.sim.model.site_name2id("gripper0_grip_site")
    return np.array(env.sim.data.site_xpos[site])


def episode_rows(env, policy, task, inits: list[int], proto) -> list[dict]:
    """One row an episode of ``policy`` on ``task`` from each of ``inits``, through the evaluator's
    episode loop: its success and steps, the object displaced most (None below MOVED_M) and by how
    much, whether that object ends lifted, and the object nearest the fingers at the end."""
    from lada.sim.episode import run_episode
    rows = []
    wait = np.asarray(proto.wait_action, dtype=np.float64)
    for i in inits:
        env.reset(i)                 # the episode's own start: its no-op steps, in which objects settle
        for _ in range(proto.num_wait_steps):   # onto the table (init states hold them ~7 cm above it)
            env.step(wait)
        start = positions(env)       # run_episode resets and waits again: the same state
        rec = run_episode(env, policy, task, i, proto)
        end, tip = positions(env), fingers(env)
        moved = {n: float(np.linalg.norm(end[n] - start[n])) for n in start}
        top = max(moved, key=moved.get)
        near = min(end, key=lambda n: float(np.linalg.norm(end[n] - tip)))
        rows.append({"init": i, "success": bool(rec["success"]), "steps": int(rec["steps"]),
                     "moved_most": top if moved[top] >= MOVED_M else None, "moved_m": round(moved[top], 3),
                     "lifted": bool(end[top][2] - start[top][2] > LIFTED_M), "nearest_fingers": near})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--suite", default="libero_goal")
    ap.add_argument("--instruction", required=True)
    ap.add_argument("--inits", default="0-19", help="init states, e.g. 0-19 or 0,3,5")
    ap.add_argument("--params", type=Path, default=Path("params.yaml"))
    ap.add_argument("--json", type=Path, default=None, help="write every episode's row here")
    a = ap.parse_args()

    from lada.policy import load_policy
    from lada.sim.base import get_suite
    from lada.sim.episode import protocol_for
    from pipeline.params import image_size, load_params, render_options

    tasks = [t for t in get_suite(a.suite) if t.instruction == a.instruction]
    if not tasks:
        sys.exit(f"{a.suite} has no task {a.instruction!r}")
    task = tasks[0]
    params = load_params(a.params)
    size = image_size(params, a.suite)
    proto = protocol_for(task, {**render_options(params), **({"image_size": size} if size else {})})
    policy = load_policy(a.checkpoint)
    if "wrist_image" in getattr(policy, "inputs", ()):
        from dataclasses import replace
        proto = replace(proto, wrist=True)
    from lada.sim.episode import protocol_env
    env = protocol_env(task, proto)
    rows = []
    for i in _inits(a.inits):
        rows += episode_rows(env, policy, task, [i], proto)
        print(json.dumps(rows[-1]), flush=True)
    env.close()
    counts = collections.Counter(r["moved_most"] for r in rows)
    print(f"{a.instruction!r}, {len(rows)} episodes, {sum(r['success'] for r in rows)} successes; "
          f"the object moved most (>= {MOVED_M * 100:.0f} cm): " + ", ".join(
              f"{k or 'none'} {v}" for k, v in counts.most_common()))
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
