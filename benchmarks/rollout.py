"""Evaluator throughput on LIBERO, four ratios measured in one run (CPU, MUJOCO_GL=egl).

1. evaluator (constant policy, in-process) vs a bare ``env.step`` loop with the same renders (target >= 0.9)
2. render on query with K=8 vs rendering every step (target >= 4x), beside the bound that a step's and a
   frame's cost put on it
3. our control step vs robosuite's ``env.step`` (the same simulation, bit for bit; no target), beside
   our two previous control steps, in ms a step; ``--only step`` measures this alone, on LIBERO and
   MimicGen
4. 2 workers vs 1, episodes per second including worker start-up (target >= 1.7x; needs 2 idle cores),
   with the evaluator's default thread split and with one thread per worker
5. batched evaluation: a LaDA policy (the default tiny model; a fixed random init, or --checkpoint)
   rolled out by W workers with E envs each (their queries batched into one forward pass) vs one
   env a worker (today's evaluator, envs_per_worker=1), episodes per second including worker
   start-up, the same episodes (target >= 1.5x)

    MUJOCO_GL=egl .venv/bin/python benchmarks/rollout.py [--episodes 4] [--max-steps 40]
    MUJOCO_GL=egl .venv/bin/python benchmarks/rollout.py --only batched [--workers 0] [--envs 4]
    MUJOCO_GL=egl .venv/bin/python benchmarks/rollout.py --only step [--step-rounds 6] [--step-steps 60]
    MUJOCO_GL=egl .venv/bin/python benchmarks/rollout.py --only substeps [--checkpoint ...] [--batch-episodes 16]

``--only substeps`` times the evaluator with the compiled substep control (lada.sim.substep, the
default), with its Python SubstepControl (the step before issue 42) and without either (robosuite's
``_pre_action`` every substep) on the same episodes, asserting the same records.

``--only step`` ends with ``step: ours X ms vs bare Y ms per control step (R.RRx)`` for
libero_object (issue 42's target: <= 1.5x), after the same line for Stack_D0.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def bare_loop(env, task, episodes: int, max_steps: int, render_every: int) -> tuple[float, int, int]:
    """Reset, wait, step a constant action, render every ``render_every`` steps -> (seconds, steps, renders)."""
    wait = np.asarray(task.protocol.wait_action, dtype=np.float64)
    steps = renders = 0
    t0 = time.perf_counter()
    for e in range(episodes):
        env.reset(e)
        for _ in range(task.protocol.num_wait_steps):
            env.step(wait)
        for t in range(max_steps):
            if t % render_every == 0:
                env.render()
                renders += 1
            env.step(wait)
            steps += 1
    return time.perf_counter() - t0, steps, renders


def step_timings(env, task, rounds: int, steps: int) -> dict[str, float]:
    """robosuite's own ``env.step``, our first control step (``_step_raw(two_phase=False)``: one
    forward fewer than robosuite's per substep), the second (``mj_step1``/``mj_step2`` around
    robosuite's controller: ``fast_substeps=False``) and ours (the same with the substeps' control
    compiled, ``lada.sim.substep``), each ``_step_raw`` followed by ``success()`` as ``env.step``
    has it, and bare MuJoCo: the same substeps as ``mj_step1``/``mj_step2`` pairs with the controls
    that ours wrote replayed into ``ctrl`` (no controller, no Python around it). Each round replays
    one expert episode's actions from one init state under all five (their order rotated round by
    round: this machine drifts), and asserts their states identical (controls too, but for bare,
    which writes only the controls it replays) -> ms a control step of each and the ratios.

    The bare replay simulates the very trajectory the others do. The earlier bare loop (kept as
    ``bare_from_reset``) stepped from the init state with the controls left at the reset, so the
    arm sagged onto other contacts than the expert's: on ``libero_object`` its substeps cost about
    two thirds of the expert trajectory's, which made the physics look cheaper than it is."""
    import mujoco

    from lada.sim.base import make_expert

    expert = make_expert(task)
    m, d = env.sim.model._model, env.sim.data._data
    substeps = int(env.raw.control_timestep / env.raw.model_timestep)
    ctrl_view = d.ctrl
    recorded: list[np.ndarray] = []          # the round's controls, one row a substep

    def bare(_a) -> None:
        for row in next(replay):
            mujoco.mj_step1(m, d)
            np.copyto(ctrl_view, row)
            mujoco.mj_step2(m, d)

    variants = {"robosuite": env.raw.step,
                "previous": lambda a: (env._step_raw(a, two_phase=False), env.success()),
                "split": lambda a: (env._step_raw(a, fast_substeps=False), env.success()),
                # the step before issue 42: lada.sim.substep's Python SubstepControl, not compiled
                "python": lambda a: (env._step_raw(a), env.success()),
                "ours": lambda a: (env._step_raw(a), env.success()),
                "bare": bare}
    t = dict.fromkeys(variants, 0.0)
    bare_reset = 0.0
    for r in range(rounds):
        env.reset(r)
        expert.reset(env)
        actions = []
        for _ in range(steps):
            actions.append(np.asarray(expert.act(env), dtype=np.float64))
            env.step(actions[-1])
        recorded = _record_substep_controls(env, r, actions, substeps)
        states = {}
        order = list(variants)[r % len(variants):] + list(variants)[:r % len(variants)]
        for which in order:
            step = variants[which]
            with python_substeps(which == "python"):
                env.reset(r)            # a new controller: its substep control is built now
                replay = iter(recorded)
                states[which] = []
                for a in actions:
                    t0 = time.perf_counter()
                    step(a)
                    t[which] += time.perf_counter() - t0
                    states[which].append(np.concatenate([env.get_state(), env.sim.data.ctrl]))
        for which in ("previous", "split", "python", "ours", "bare"):
            assert np.array_equal(states[which], states["robosuite"]), f"{task.suite}: {which} != robosuite"
        # the earlier bare loop: as many substeps from the same init state, controls as the reset left them
        env.reset(r)
        t0 = time.perf_counter()
        for _ in range(steps * substeps):
            mujoco.mj_step1(m, d)
            mujoco.mj_step2(m, d)
        bare_reset += time.perf_counter() - t0
    n = rounds * steps
    res = {f"{which}_step_ms": 1e3 * v / n for which, v in t.items() if which != "bare"}
    res["bare_physics_step_ms"] = 1e3 * t["bare"] / n
    res["bare_from_reset_step_ms"] = 1e3 * bare_reset / n
    for which in ("split", "ours"):       # the share of a step that is not MuJoCo's own stepping
        res[f"{which}_python_share"] = 1.0 - t["bare"] / t[which]
    res["ours_vs_bare"] = t["ours"] / t["bare"]                    # issue 42's target: <= 1.5
    res["ours_vs_bare_from_reset"] = t["ours"] / bare_reset
    res["step_speedup"] = t["robosuite"] / t["ours"]              # our control step vs robosuite's env.step
    res["previous_step_speedup"] = t["robosuite"] / t["previous"]
    res["ours_vs_previous"] = t["previous"] / t["ours"]
    res["ours_vs_split"] = t["split"] / t["ours"]                # the substep control alone
    res["ours_vs_python"] = t["python"] / t["ours"]              # compiled vs the step before issue 42
    return res


@contextlib.contextmanager
def python_substeps(on: bool = True):
    """Inside (if ``on``), substep controls built from now on are ``lada.sim.substep``'s Python
    ``SubstepControl``, the control step before issue 42 (each reset builds a new one)."""
    import lada.sim.substep_kernel as kernel

    if not on:
        yield
        return
    saved = kernel.compiled_available
    kernel.compiled_available = lambda: False
    try:
        yield
    finally:
        kernel.compiled_available = saved


def _record_substep_controls(env, init: int, actions: list, substeps: int) -> list[np.ndarray]:
    """The controls our control step writes on each physics substep of the episode from ``init``
    under ``actions`` -> one (substeps, nu) array a control step. The substeps run one call each
    (``substeps(a, 1)``, the same simulation as one call for all), so ``ctrl`` can be read between."""
    import mujoco

    env.reset(init)
    raw, m, d = env.raw, env.sim.model._model, env.sim.data._data
    out = []
    for a in actions:
        raw.timestep += 1
        rows = []
        mujoco.mj_forward(m, d)
        control = env._substep_control()
        control.policy_substep(a)
        rows.append(d.ctrl.copy())
        mujoco.mj_step(m, d)
        for _ in range(substeps - 1):
            control.substeps(a, 1)
            rows.append(d.ctrl.copy())
        raw.cur_time += raw.control_timestep
        raw._post_action(a)
        out.append(np.stack(rows))
    return out


def step_only(args) -> dict[str, float]:
    """``step_timings`` on a LIBERO and a MimicGen scene (no renders, no workers)."""
    from lada.sim.base import get_suite, make_env

    res: dict[str, float] = {}
    for suite in ("libero_object", "Stack_D0"):
        task = get_suite(suite)[0]
        env = make_env(task)
        try:
            res.update({f"{suite}_{k}": v for k, v in step_timings(env, task, args.step_rounds,
                                                                   args.step_steps).items()})
        finally:
            env.close()
    return res


def step_and_frame_ms(env, task, rounds: int = 5) -> tuple[float, float]:
    """Alternating rounds of 40 steps and 10 renders -> (ms a step, ms a frame). With them,
    (step + frame) / (step + frame / K) is the most rendering once per K-action chunk can gain."""
    wait = np.asarray(task.protocol.wait_action, dtype=np.float64)
    t_step = t_frame = 0.0
    for r in range(rounds):
        env.reset(r)
        t0 = time.perf_counter()
        for _ in range(40):
            env.step(wait)
        t1 = time.perf_counter()
        for _ in range(10):
            env.render()
        t_step, t_frame = t_step + t1 - t0, t_frame + time.perf_counter() - t1
    return 1e3 * t_step / (40 * rounds), 1e3 * t_frame / (10 * rounds)


class FreshLadaPolicy:
    """Picklable factory of a LaDA policy without a checkpoint: the profile's tiny model at a fixed
    random init (torch seed 0, the same in every worker) and a normaliser of fixed statistics."""

    def __init__(self, chunk: int = 8, clip_model: str | None = None) -> None:
        self.chunk, self.clip_model = chunk, clip_model

    def identity(self) -> str:
        return f"benchmarks.rollout.FreshLadaPolicy(chunk={self.chunk}, clip_model={self.clip_model})"

    def __call__(self):
        import torch
        from lada.model import LadaModel, ModelConfig
        from lada.policy import LadaPolicy
        from lada.primitives import PrimitiveSpec
        from lada.train.normalize import ActionNormalizer, compute_stats
        torch.manual_seed(0)
        name = {"clip_model": self.clip_model} if self.clip_model else {}      # else ModelConfig's default
        model = LadaModel(ModelConfig(chunk=self.chunk, pretrained=None, **name), PrimitiveSpec.from_params({})).eval()
        acts = np.random.default_rng(0).normal(0, [0.01] * 3 + [0.05] * 3 + [0.5], (256, 7))
        acts[:, 6] = acts[:, 6] > 0
        return LadaPolicy(model, ActionNormalizer(compute_stats(acts.astype(np.float32)), "q01_q99"), 1.0)


class TimedFactory:
    """Wraps a policy factory; the policies it builds add the seconds of their queries (``predict``,
    ``predict_batch``) to ``self.seconds`` and the queries they answered to ``self.queries``.
    In-process evaluation only (workers=0): the evaluator calls this very object, so the share of a
    rollout spent in the policy can be read off it."""

    def __init__(self, factory) -> None:
        self.factory, self.seconds, self.queries = factory, 0.0, 0

    def identity(self) -> str:
        ident = getattr(self.factory, "identity", None)
        return ident() if callable(ident) else repr(self.factory)

    def __call__(self):
        policy, timer = self.factory(), self

        def timed(fn, batched: bool):
            def call(images, instructions):
                t0 = time.perf_counter()
                try:
                    return fn(images, instructions)
                finally:
                    timer.seconds += time.perf_counter() - t0
                    timer.queries += len(instructions) if batched else 1
            return call

        for name in ("predict", "predict_batch"):
            if hasattr(policy, name):
                setattr(policy, name, timed(getattr(policy, name), name == "predict_batch"))
        return policy


def _libero_object_setup(args) -> tuple[list, dict, object, list[int]]:
    """The first ``--tasks`` tasks of libero_object, the evaluation stage's protocol overrides (params
    render options and the benchmark's image size, ``--batch-max-steps``), the policy factory
    (``--checkpoint``, else the profile's model at a fixed random init) and the init states."""
    from lada.model import ModelConfig
    from lada.policy import PolicyFactory
    from lada.sim.base import get_suite
    from pipeline.params import image_size, load_params, render_options

    tasks = get_suite("libero_object")[: args.tasks]
    params = load_params()
    size = image_size(params, tasks[0].suite)
    over = {**render_options(params), **({"image_size": size} if size else {}), "max_steps": args.batch_max_steps}
    if not args.checkpoint:
        over["action_chunk"] = 8
    factory = (PolicyFactory(args.checkpoint) if args.checkpoint else
               FreshLadaPolicy(8, args.clip_model or ModelConfig.from_params(params.get("model")).clip_model))
    return tasks, over, factory, list(range(args.batch_episodes // len(tasks)))


def batched(args) -> dict[str, float]:
    """W workers x E envs (batched queries) vs W workers x 1 env, a LaDA policy, the same episodes
    in alternating rounds. In-process (W = 0) it also measures the policy's share p of the one-env
    rollout, which bounds what batching can gain: 1 / (1 - p + p / E), if a batch of E queries cost
    no more than one."""
    from lada.sim.rollout import evaluate, read_records

    tasks, over, base, inits = _libero_object_setup(args)
    n = len(inits) * len(tasks)
    seconds = {1: 0.0, args.envs: 0.0}
    policy_s = {1: 0.0, args.envs: 0.0}
    queries = {1: 0, args.envs: 0}
    outcomes: dict[int, list] = {}
    with tempfile.TemporaryDirectory() as tmp:
        factory = TimedFactory(base)
        if args.workers == 0:
            # in-process: build each run's envs (and load the model) out of the timing, so the
            # ratio is the steady state of a long evaluation, not env construction
            for e in seconds:
                evaluate(factory, tasks, over, workers=0, out_parquet=Path(tmp) / f"warm{e}.parquet",
                         inits=list(range(e)), envs_per_worker=e)
        for r in range(args.batch_rounds):
            for e in (seconds if r % 2 == 0 else reversed(list(seconds))):
                factory.seconds, factory.queries = 0.0, 0
                out = Path(tmp) / f"e{e}_r{r}.parquet"
                t0 = time.perf_counter()
                evaluate(factory, tasks, over, workers=args.workers, out_parquet=out, inits=inits, envs_per_worker=e)
                seconds[e] += time.perf_counter() - t0
                policy_s[e] += factory.seconds
                queries[e] += factory.queries
                rec = sorted((x["task_id"], x["init_index"], x["success"], x["steps"]) for x in read_records(out))
                assert outcomes.setdefault(e, rec) == rec, f"E={e}: outcomes changed between rounds"
    E = args.envs
    res: dict[str, float] = {f"episodes_per_s_{args.workers}w_x_{e}env": args.batch_rounds * n / s for e, s in seconds.items()}
    res["batched_vs_one_env_per_worker"] = seconds[1] / seconds[E]
    if args.workers == 0:
        p = policy_s[1] / seconds[1]
        res["policy_share_1env"] = p
        res["policy_ms_a_query_1env"] = 1e3 * policy_s[1] / max(1, queries[1])
        res[f"policy_ms_a_query_{E}env"] = 1e3 * policy_s[E] / max(1, queries[E])
        res["bound_if_a_batch_cost_one_query"] = 1.0 / (1.0 - p + p / E)
    res["episodes"] = n
    res["same_outcomes"] = float(outcomes[1] == outcomes[E])
    res["episodes_differing"] = float(sum(a != b for a, b in zip(outcomes[1], outcomes[E])))
    res["successes_1env"] = float(sum(o[2] for o in outcomes[1]))
    res[f"successes_{E}env"] = float(sum(o[2] for o in outcomes[E]))
    return res


def substeps(args) -> dict[str, float]:
    """The evaluator with the compiled substep control (``lada.sim.substep``, the default), with its
    Python ``SubstepControl`` (the step before issue 42) and without either
    (``_step_raw(fast_substeps=False)``, robosuite's ``_pre_action`` on every substep), one env in
    this process, a LaDA or CLIP-RT* policy, the same episodes in rotating rounds, envs built
    before the timing. Asserts the same records (task, init, success, steps) all three ways: the
    simulation is the same bit for bit, so only the time may differ."""
    from lada.sim.rollout import evaluate, read_records
    from lada.sim.scene_env import RobosuiteSceneMixin

    tasks, over, factory, inits = _libero_object_setup(args)
    ours = RobosuiteSceneMixin._step_raw

    def split(self, action, two_phase=True, fast_substeps=True):
        return ours(self, action, two_phase, False)

    seconds = {"ours": 0.0, "python": 0.0, "split": 0.0}
    outcomes: dict[str, list] = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            evaluate(factory, tasks, over, workers=0, out_parquet=Path(tmp) / "warm.parquet", inits=[0])
            for r in range(args.batch_rounds):
                names = list(seconds)
                for which in names[r % 3:] + names[:r % 3]:
                    RobosuiteSceneMixin._step_raw = split if which == "split" else ours
                    out = Path(tmp) / f"{which}_r{r}.parquet"
                    t0 = time.perf_counter()
                    with python_substeps(which == "python"):
                        evaluate(factory, tasks, over, workers=0, out_parquet=out, inits=inits)
                    seconds[which] += time.perf_counter() - t0
                    rec = sorted((x["task_id"], x["init_index"], x["success"], x["steps"]) for x in read_records(out))
                    assert outcomes.setdefault(which, rec) == rec, f"{which}: outcomes changed between rounds"
    finally:
        RobosuiteSceneMixin._step_raw = ours
    assert outcomes["ours"] == outcomes["split"] == outcomes["python"], "the substep control changed an episode"
    n = len(outcomes["ours"])
    return {"episodes": n, "steps": float(sum(o[3] for o in outcomes["ours"])),
            "successes": float(sum(o[2] for o in outcomes["ours"])),
            **{f"episodes_per_s_{k}": args.batch_rounds * n / v for k, v in seconds.items()},
            "ours_vs_split": seconds["split"] / seconds["ours"],
            "ours_vs_python": seconds["python"] / seconds["ours"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=40)
    ap.add_argument("--only", choices=("all", "batched", "step", "substeps"), default="all")
    ap.add_argument("--workers", type=int, default=0, help="batched section: worker processes (0: in this "
                    "process, envs built before the timing; >0: a pool, start-up and env builds included)")
    ap.add_argument("--envs", type=int, default=4, help="batched section: envs per worker")
    ap.add_argument("--tasks", type=int, default=1, help="batched section: libero_object tasks")
    ap.add_argument("--batch-episodes", type=int, default=16, help="batched section: episodes (over the tasks)")
    ap.add_argument("--batch-max-steps", type=int, default=160, help="batched section: steps an episode")
    ap.add_argument("--batch-rounds", type=int, default=2, help="batched section: alternating rounds of each setting")
    ap.add_argument("--checkpoint", default=None, help="batched section: a fine-tuned checkpoint (default: "
                    "the profile's model at a fixed random init)")
    ap.add_argument("--clip-model", default=None, help="batched section, no --checkpoint: the model "
                    "(default: params.yaml model.clip_model; e.g. lada-tiny, the 96-px ViT)")
    ap.add_argument("--step-rounds", type=int, default=6, help="step section: init states (one expert episode each)")
    ap.add_argument("--step-steps", type=int, default=60, help="step section: control steps an episode")
    args = ap.parse_args()
    if args.only == "step":
        res = step_only(args)
        res["cpu_count"] = os.cpu_count() or 0
        res["load_avg_1min"] = os.getloadavg()[0]
        print(json.dumps({k: round(v, 3) for k, v in res.items()}, indent=1))
        # issue 42's line last, for libero_object (the scene it was set on); Stack_D0's before it
        for suite, prefix in (("Stack_D0", "Stack_D0 step"), ("libero_object", "step")):
            print(f"{prefix}: ours {res[f'{suite}_ours_step_ms']:.2f} ms vs bare {res[f'{suite}_bare_physics_step_ms']:.2f} ms "
                  f"per control step ({res[f'{suite}_ours_vs_bare']:.2f}x)")
        return
    if args.only == "substeps":
        res = substeps(args)
        res["load_avg_1min"] = os.getloadavg()[0]
        print(json.dumps({k: round(v, 3) for k, v in res.items()}, indent=1))
        return
    if args.only == "batched":
        res = batched(args)
        res["cpu_count"] = os.cpu_count() or 0
        res["load_avg_1min"] = os.getloadavg()[0]
        print(json.dumps({k: round(v, 3) for k, v in res.items()}, indent=1))
        r = res["batched_vs_one_env_per_worker"]
        bound = res.get("bound_if_a_batch_cost_one_query")
        print(f"{'batched_vs_one_env_per_worker':30s} {r:6.2f}  (target >= 1.5)  {'ok' if r >= 1.5 else 'BELOW'}"
              + (f"  bound {bound:.2f} at policy share {res['policy_share_1env']:.3f}" if bound else ""))
        return
    from lada.sim.base import get_suite
    from lada.sim.pool import LOCAL_CACHE
    from lada.sim.rollout import ConstantPolicy, evaluate

    task = get_suite("libero_object")[0]
    over = {"max_steps": args.max_steps, "action_chunk": 8}
    proto = task.protocol.__class__(**{**task.protocol.__dict__, **over})
    env = LOCAL_CACHE.get(task, proto)         # the evaluator's own in-process env: same build, same renders
    env.render()                                # warm the GL context out of the timings
    n = args.episodes
    res: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        t_bare, steps, renders = bare_loop(env, task, n, args.max_steps, 8)
        t0 = time.perf_counter()
        evaluate(ConstantPolicy(), [task], over, workers=0, out_parquet=Path(tmp) / "w0.parquet", inits=list(range(n)))
        t_eval = time.perf_counter() - t0
        res["evaluator_vs_bare"] = t_bare / t_eval
        res["bare_steps_per_s"] = steps / t_bare
        res["bare_renders_per_s"] = renders / t_bare
        # Alternating one-episode rounds: this machine drifts 20-40% between runs a minute apart.
        t_every = t_query = 0.0
        renders_e = 0
        for _ in range(max(1, n // 2)):
            t, _, r = bare_loop(env, task, 1, args.max_steps, 1)
            t_every, renders_e = t_every + t, renders_e + r
            t_query += bare_loop(env, task, 1, args.max_steps, 8)[0]
        res["render_on_query_speedup"] = t_every / t_query
        res["render_every_step_renders_per_s"] = renders_e / t_every
        res.update(step_timings(env, task, args.step_rounds, args.step_steps))
        res["step_ms"], res["frame_ms"] = step_and_frame_ms(env, task)
        res["render_on_query_bound"] = (res["step_ms"] + res["frame_ms"]) / (res["step_ms"] + res["frame_ms"] / 8)
        # Worker scaling, twice. (a) The evaluator's default split of the cores: one worker gets
        # both cores (llvmpipe renders on 2 threads), two workers one each, so the ratio counts
        # only what rendering on one thread leaves idle. (b) One thread per worker whatever the
        # count (LP_NUM_THREADS / OMP_NUM_THREADS set here, inherited by the spawned workers):
        # the evaluator's own parallel scaling at fixed per-worker resources.
        for mode in ("default_split", "one_thread_each"):
            if mode == "one_thread_each":
                os.environ["LP_NUM_THREADS"] = os.environ["OMP_NUM_THREADS"] = "1"
            eps = {}
            for w in (1, 2):
                t0 = time.perf_counter()
                evaluate(ConstantPolicy(), [task], over, workers=w,
                         out_parquet=Path(tmp) / f"{mode}_w{w}.parquet", inits=list(range(2 * n)))
                eps[w] = 2 * n / (time.perf_counter() - t0)
            suffix = "" if mode == "default_split" else "_one_thread_each"
            res[f"episodes_per_s_1_worker{suffix}"] = eps[1]
            res[f"episodes_per_s_2_workers{suffix}"] = eps[2]
            res[f"two_vs_one_worker{suffix}"] = eps[2] / eps[1]
    res["cpu_count"] = os.cpu_count() or 0
    res["load_avg_1min"] = os.getloadavg()[0]
    print(json.dumps({k: round(v, 3) for k, v in res.items()}, indent=1))
    for name, target in (("evaluator_vs_bare", 0.9), ("render_on_query_speedup", 4.0), ("two_vs_one_worker", 1.7),
                         ("two_vs_one_worker_one_thread_each", 1.7)):
        print(f"{name:26s} {res[name]:6.2f}  (target >= {target})  {'ok' if res[name] >= target else 'BELOW'}")


if __name__ == "__main__":
    main()
