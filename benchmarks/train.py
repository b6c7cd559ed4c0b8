"""Training throughput on this machine: samples/s of pretraining (each variant) and fine-tuning
with the default tiny model, on in-memory frames (no decoding cost), batch 32, for each CPU thread
setting of the training configs (``threads``: 0 = the process default, torch's one thread per
core, what training ran with before the knob; 1; 2 ...), in one run.

    .venv/bin/python benchmarks/train.py [--steps 8] [--threads 0,1,2] [--variants lada,no_scl,no_aw,clip_rt]
    .venv/bin/python benchmarks/train.py --side-by-side [--steps 30] [--rounds 2]
    .venv/bin/python benchmarks/train.py --step-options [--steps 30] [--rounds 2]
    .venv/bin/python benchmarks/train.py --components [--rounds 2] [--batch 32]
    .venv/bin/python benchmarks/train.py --cache [--steps 40] [--rounds 2]

Prints the best and the median samples/s over the steps after the first (the best is the least
disturbed by other processes on a shared machine, as timeit's minimum), the ratio of each setting's
median to the default's, and the largest difference of its per-step loss curve from the default's
(same seed, same batches: only the thread count differs). ``finetune/l1`` trains every parameter
with augmentation; ``finetune/l1 default`` is the default profile's fine-tuning
(``finetune.freeze: none``, ``finetune.augment.enabled: false``).

``--side-by-side`` measures what ``lada repro`` does with the cores (pipeline/scheduler.py), for
pretraining (lada) and fine-tuning: the machine's training throughput with one process per core at
one thread each, running at once, each pinned to its core, with the library's NHWC image tower,
against the default before issue 21: one process with one thread per core and the tower in NCHW.
Rounds of the same steps alternate. The samples/s of each are the sums over processes of their
median step rates; each kind's last line is
``side by side, <kind>: N x 1 thread X samples/s vs 1 x N threads Y samples/s (R.RRx)``.

``--components`` times, at one thread and in alternating rounds, the forward and backward of each
part of a training step with the default model: the image tower on a batch of model-size frames,
the text tower on Table 1's instructions (params.yaml ``eval.libero.tasks``) (a batch repeats them; each distinct row is encoded
once), LaDA's whole fine-tuning path (fusion, adapter, action head, L1), and CLIP-RT*'s two text
paths (its 50 motion phrases and its prompted instructions, trimmed to their last token as its
training runs them, and the phrases untrimmed). Its last line is
``components: image tower X ms, text tower Y ms, lada step Z ms, clip_rt phrases P ms (untrimmed U ms), clip_rt prompt Q ms``.

``--cache`` times a fine-tuning step (chunk 8, one thread, no augmentation) on the same labelled frames
three ways in alternating rounds: end to end with the old default's random-init ``lada-tiny-rn``
towers, end to end with the pretrained towers (frozen trunks), and on the trunk features that
``lada features`` caches (the default profile). Its last line is
``cache: fine-tuning step on cached features X ms vs end-to-end Y ms (lada-tiny-rn, R.RRx) and Z ms (...)``.

``--step-options`` measures the CPU options issue 21 names, each in its own one-thread process,
in alternating rounds: ``nchw`` (the image tower in NCHW, as before 2026-12-17: the baseline),
``default`` (the library: a ModifiedResNet tower in NHWC), ``compile`` (``torch.compile`` of the
image tower, used where gradients are on, timed after its compilation) and ``bf16`` (CPU autocast
to bfloat16 around the forward), the last two on top of the library. They are applied here, from
outside the library. For pretraining (lada) and fine-tuning it prints each option's median
samples/s, its ratio to ``nchw`` and its largest per-step loss difference from ``nchw``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def _train(kind: str, threads: int, steps: int, batch: int, skip: int = 1, **cfg) -> tuple[list[float], list[float]]:
    """One ``kind`` run (pretrain | finetune) on in-memory frames (128 px, 4 batches of training
    items): (samples/s of the steps after the first ``skip``, the loss of every step). ``cfg``: more
    config fields (pretraining's ``variant``, fine-tuning's ``augment``); fine-tuning uses chunk 8."""
    from train_fixtures import FinetuneItems, PretrainItems
    from lada.train import FinetuneConfig, PretrainConfig, finetune, pretrain
    speeds: list[float] = []
    curve: list[float] = []

    def log(m, s):
        if "samples_per_s" in m:
            curve.append(m["loss"])
            if s > skip:
                speeds.append(m["samples_per_s"])
    common = dict(threads=threads, batch_size=batch, steps=steps, eval_every=10**6, eval_batches=1,
                  checkpoint_every=10**6, **cfg)
    with tempfile.TemporaryDirectory() as d:
        if kind == "pretrain":
            pretrain(PretrainConfig(**common), d, log_fn=log,
                     train_data=PretrainItems(4 * batch, size=128), heldout_data=PretrainItems(batch, size=128, seed=1))
        else:
            finetune(FinetuneConfig(model={"chunk": 8}, **common), d, log_fn=log,
                     train_data=FinetuneItems(4 * batch, size=128, chunk=8), heldout_data=FinetuneItems(batch, size=128, chunk=8))
    return speeds, curve


STEP_OPTIONS = ("nchw", "default", "compile", "bf16")


def _apply_option(option: str) -> None:
    """Patch the library for one ``--step-options`` candidate (this worker process only): ``nchw``
    the image tower as it ran before 2026-12-17 (NCHW), ``default`` the library as it is (a
    ModifiedResNet in NHWC, lada/model.py), ``compile`` and ``bf16`` on top of the library."""
    import lada.model as M
    import lada.train.loop as L
    if option == "bf16":
        L.nullcontext = lambda: torch.autocast("cpu", dtype=torch.bfloat16)   # the engine's non-CUDA context
    elif option == "nchw":
        init = M.LadaModel.__init__

        def nchw_init(self, *a, **k):
            init(self, *a, **k)
            self._channels_last = False
            self.clip.visual.to(memory_format=torch.contiguous_format)
        M.LadaModel.__init__ = nchw_init
    elif option == "compile":
        encode = M.LadaModel.encode_image

        def encode_image(self, pixels):
            if not torch.is_grad_enabled():
                return encode(self, pixels)
            fast = self.__dict__.get("_compiled_visual")      # not a registered submodule: no state_dict keys
            if fast is None:
                fast = self.__dict__["_compiled_visual"] = torch.compile(self.clip.visual, dynamic=False)
            if self._channels_last:
                pixels = pixels.contiguous(memory_format=torch.channels_last)
            return fast(pixels)
        M.LadaModel.encode_image = encode_image
    elif option != "default":
        raise SystemExit(f"unknown step option {option!r}; choose from {', '.join(STEP_OPTIONS)}")


def _option_worker(option: str, kind: str, threads: int, steps: int, batch: int, skip: int = 2) -> dict:
    """One run of ``kind`` (pretrain | finetune, the default profile's) at ``threads`` with
    ``option``: median samples/s over the steps after the first ``skip`` (compilation happens in
    the first) and the per-step losses."""
    _apply_option(option)
    cfg = {"variant": "lada"} if kind == "pretrain" else {"augment": {"enabled": False}}
    speeds, curve = _train(kind, threads, steps, batch, skip=skip, **cfg)
    return {"samples_per_s": float(torch.tensor(speeds).median()), "losses": curve}


def step_options(steps: int, batch: int, rounds: int) -> None:
    core = sorted(os.sched_getaffinity(0))[:1]
    for kind in ("pretrain", "finetune"):
        rates: dict[str, list[float]] = {o: [] for o in STEP_OPTIONS}
        curves: dict[str, list[float]] = {}
        for _ in range(rounds):
            for option in STEP_OPTIONS:
                out = subprocess.run([sys.executable, __file__, "--option-worker", option, "--kind", kind, "--worker", "1",
                                      "--steps", str(steps), "--batch", str(batch)], capture_output=True, text=True,
                                     preexec_fn=lambda: os.sched_setaffinity(0, core))
                if out.returncode:
                    raise SystemExit(f"{kind} {option} failed:\n{out.stderr[-2000:]}")
                res = json.loads(out.stdout.strip().splitlines()[-1])
                rates[option].append(res["samples_per_s"])
                curves[option] = res["losses"]
        base = float(torch.tensor(rates["nchw"]).median())
        for option in STEP_OPTIONS:
            med = float(torch.tensor(rates[option]).median())
            dl = max(abs(x - y) for x, y in zip(curves[option], curves["nchw"]))
            print(f"{kind:8s} {option:13s} median {med:6.1f} samples/s ({', '.join(f'{x:.1f}' for x in rates[option])})  "
                  f"vs nchw {med / base:4.2f}x  max |loss - loss(nchw)| {dl:.2e}", flush=True)
    print(f"batch {batch}, {steps} steps, 1 thread, {rounds} rounds; load_avg_1min {os.getloadavg()[0]:.2f}")


def components(batch: int, rounds: int, reps: int = 10) -> dict[str, float]:
    """Median ms (over ``rounds`` alternating rounds of ``reps`` calls, after a warm-up call) of the
    forward + backward of each part of a training step, one thread, the default model."""
    from lada.baselines import clip_rt as C
    from lada.model import LadaModel, ModelConfig
    from lada.sim.base import get_suite

    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = LadaModel(ModelConfig(chunk=8))
    import yaml

    # Table 1's task instructions: the default profile's eval.libero.tasks, as the registry words them
    tasks = yaml.safe_load((Path(__file__).resolve().parents[1] / "params.yaml").read_text())["eval"]["libero"]["tasks"]
    instructions = [get_suite(s)[t].instruction for s, ts in tasks.items() for t in ts]
    rows = [instructions[i % len(instructions)] for i in range(batch)]
    pixels = torch.randn(batch, 3, model.image_size, model.image_size)
    tokens = model.tokenize(rows)
    # a full-size vocabulary (every axis with MAGNITUDES_PER_SIGN values a sign): the phrase count
    # is what costs; a run fits its own magnitudes to its training actions
    demo = np.random.default_rng(0).normal(scale=[0.01] * 3 + [0.05] * 3 + [1.0], size=(2000, 7))
    phrases = model.tokenize(C.fit_vocabulary(demo).phrases)
    prompts = model.tokenize(C.prompted(rows))
    target = torch.randn(batch, 8, 7)

    def lada_step() -> torch.Tensor:
        return (model.predict_actions(model.action_embedding(pixels, tokens)) - target).abs().mean()

    parts = {
        "image tower": lambda: model.encode_image(pixels).sum(),
        "text tower": lambda: model.encode_text(tokens).sum(),
        "lada step": lada_step,
        "clip_rt phrases": lambda: model.encode_text(phrases, trim=True).sum(),
        "clip_rt phrases untrimmed": lambda: model.encode_text(phrases).sum(),
        "clip_rt prompt": lambda: model.encode_text(prompts, trim=True).sum(),
    }
    times: dict[str, list[float]] = {k: [] for k in parts}
    for fn in parts.values():
        fn().backward()
    for _ in range(rounds):
        for name, fn in parts.items():
            model.zero_grad(set_to_none=True)
            t0 = time.perf_counter()
            for _ in range(reps):
                fn().backward()
            times[name].append(1e3 * (time.perf_counter() - t0) / reps)
    return {k: float(torch.tensor(v).median()) for k, v in times.items()}


def side_by_side(steps: int, batch: int, rounds: int) -> None:
    """For pretraining and fine-tuning: today's default use of the cores (one 1-thread process per
    core at once, each pinned, the library's NHWC tower) against the default before issue 21 (one
    process with a thread per core, NCHW), in alternating rounds of the same steps."""
    cores = sorted(os.sched_getaffinity(0))
    n = len(cores)

    def launch(kind: str, option: str, threads: int, core_set: list[int]) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, __file__, "--option-worker", option, "--kind", kind,
                                 "--worker", str(threads), "--steps", str(steps), "--batch", str(batch)],
                                stdout=subprocess.PIPE, text=True, preexec_fn=lambda: os.sched_setaffinity(0, core_set))

    def rate(procs: list[subprocess.Popen]) -> float:
        outs = [p.communicate()[0] for p in procs]
        if any(p.returncode for p in procs):
            raise SystemExit(f"a worker failed: {outs}")
        return sum(json.loads(o.strip().splitlines()[-1])["samples_per_s"] for o in outs)

    for kind in ("pretrain", "finetune"):
        one, many = [], []
        for r in range(rounds):
            one.append(rate([launch(kind, "nchw", n, cores)]))
            many.append(rate([launch(kind, "default", 1, [c]) for c in cores]))
            print(f"{kind} round {r + 1}: {n} x 1 thread {many[-1]:.1f} samples/s, 1 x {n} threads (nchw) {one[-1]:.1f} "
                  f"samples/s (load_avg_1min {os.getloadavg()[0]:.2f})", flush=True)
        a, b = sum(many) / rounds, sum(one) / rounds
        print(f"side by side, {kind}: {n} x 1 thread {a:.1f} samples/s vs 1 x {n} threads {b:.1f} samples/s ({a / b:.2f}x)",
              flush=True)


CACHE_RUNS = {   # name -> model config of the fine-tune timed by --cache
    "end-to-end (lada-tiny-rn, the old default)": dict(clip_model="lada-tiny-rn", pretrained=None, freeze="none"),
    "end-to-end (pretrained towers, frozen trunks)": dict(clip_model="lada-effnet-minilm", pretrained="wheels",
                                                          freeze="towers"),
    "cached features (pretrained towers, the default)": dict(clip_model="lada-effnet-minilm", pretrained="wheels",
                                                             freeze="towers"),
}


def cache_side_by_side(steps: int, batch: int, rounds: int) -> dict[str, float]:
    """Median ms of a fine-tuning step (chunk 8, no augmentation, one thread) of each CACHE_RUNS
    entry on the same labelled frames (128 px PNGs, 12 episodes), in alternating rounds; the cached
    run reads the features `lada features` would write (computed once, not timed)."""
    from train_fixtures import write_frames
    from lada.data.features import compute_features
    from lada.model import LadaModel, ModelConfig
    from lada.train import FinetuneConfig, finetune
    torch.set_num_threads(1)
    times: dict[str, list[float]] = {k: [] for k in CACHE_RUNS}
    with tempfile.TemporaryDirectory() as d:
        frames = Path(d) / "labelled" / "bench"
        write_frames(frames, episodes=12, steps=24, size=128)
        compute_features(frames, LadaModel(ModelConfig(**CACHE_RUNS["cached features (pretrained towers, the default)"])),
                         Path(d) / "features" / "bench")
        for r in range(rounds):
            for name, model in CACHE_RUNS.items():
                ms: list[float] = []

                def log(m, s, ms=ms):
                    if "samples_per_s" in m and s > 2:         # the first steps warm caches up
                        ms.append(1000.0 * batch / m["samples_per_s"])
                cfg = FinetuneConfig(sources={"bench": str(frames)}, model=ModelConfig(chunk=8, **model), threads=1,
                                     steps=steps, batch_size=batch, eval_every=10**6, eval_batches=1,
                                     checkpoint_every=10**6, heldout_fraction=0.1, augment={"enabled": False},
                                     feature_root=str(Path(d) / "features") if name.startswith("cached") else None)
                finetune(cfg, Path(d) / f"run{r}-{len(times[name])}", log_fn=log)
                times[name].extend(ms)
    return {k: float(np.median(v)) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--threads", default="0,1,2", help="thread settings, in order (0 = process default; run it first)")
    ap.add_argument("--variants", default="lada,no_scl,no_aw,clip_rt")
    ap.add_argument("--side-by-side", action="store_true", help="one 1-thread training per core at once vs one "
                    "process with a thread per core (what lada repro does with the cores)")
    ap.add_argument("--rounds", type=int, default=2, help="--side-by-side: alternating rounds")
    ap.add_argument("--step-options", action="store_true", help="nchw vs the default (NHWC), compile and bf16 "
                    "autocast, one thread, alternating rounds")
    ap.add_argument("--components", action="store_true", help="ms of each part of a training step's forward and "
                    "backward (image tower, text tower, LaDA's step, CLIP-RT*'s text paths), one thread")
    ap.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)   # internal: a worker's threads
    ap.add_argument("--option-worker", default=None, help=argparse.SUPPRESS)     # internal: one run with an option
    ap.add_argument("--kind", default="finetune", help=argparse.SUPPRESS)
    ap.add_argument("--cache", action="store_true", help="a fine-tuning step on cached trunk features vs end to end "
                    "(the old default's tiny towers, and the pretrained towers without the cache), side by side")
    a = ap.parse_args()
    if a.cache:
        ms = cache_side_by_side(a.steps if a.steps != 8 else 40, a.batch, a.rounds)
        for k, v in ms.items():
            print(f"{k:50s} {v:8.1f} ms a step", flush=True)
        names = list(CACHE_RUNS)
        print(f"batch {a.batch}, chunk 8, 1 thread, {a.rounds} rounds; load_avg_1min {os.getloadavg()[0]:.2f}")
        print(f"cache: fine-tuning step on cached features {ms[names[2]]:.1f} ms vs end-to-end "
              f"{ms[names[0]]:.1f} ms (lada-tiny-rn, {ms[names[0]] / ms[names[2]]:.2f}x) and "
              f"{ms[names[1]]:.1f} ms (the same towers uncached, {ms[names[1]] / ms[names[2]]:.2f}x)")
        return
    if a.option_worker is not None:
        print(json.dumps(_option_worker(a.option_worker, a.kind, a.worker or 1, a.steps, a.batch)))
        return
    if a.components:
        ms = components(a.batch, a.rounds)
        for k, v in ms.items():
            print(f"{k:26s} {v:7.1f} ms", flush=True)
        print(f"batch {a.batch}, 1 thread, {a.rounds} rounds; load_avg_1min {os.getloadavg()[0]:.2f}")
        print(f"components: image tower {ms['image tower']:.1f} ms, text tower {ms['text tower']:.1f} ms, "
              f"lada step {ms['lada step']:.1f} ms, clip_rt phrases {ms['clip_rt phrases']:.1f} ms "
              f"(untrimmed {ms['clip_rt phrases untrimmed']:.1f} ms), clip_rt prompt {ms['clip_rt prompt']:.1f} ms")
        return
    if a.step_options:
        step_options(a.steps, a.batch, a.rounds)
        return
    if a.side_by_side:
        side_by_side(a.steps, a.batch, a.rounds)
        return
    settings = [int(t) for t in a.threads.split(",")]
    default_threads = torch.get_num_threads()
    rates: dict[tuple[str, int], tuple[float, float]] = {}
    losses: dict[tuple[str, int], list[float]] = {}
    for t in settings:
        # the default profile fine-tunes every parameter without augmentation (params.yaml)
        runs = [(f"pretrain/{v}", "pretrain", {"variant": v}) for v in a.variants.split(",")] + [
            ("finetune/l1", "finetune", {}), ("finetune/l1 default", "finetune", {"augment": {"enabled": False}})]
        for key, kind, cfg in runs:
            speeds, curve = _train(kind, t, a.steps, a.batch, **cfg)
            rates[(key, t)] = (max(speeds), float(torch.tensor(speeds).median()))
            losses[(key, t)] = curve
    from lada.model import ModelConfig, open_clip_module
    name = ModelConfig().clip_model
    size = open_clip_module().get_model_config(name)["vision_cfg"]["image_size"]
    print(f"batch {a.batch}, {a.steps} steps, images 128x128 -> {name} at {size}px; threads 0 = process default "
          f"({default_threads} torch threads); cpu_count {os.cpu_count()}, load_avg_1min {os.getloadavg()[0]:.2f}")
    base_t = settings[0]
    for (k, t), (best, median) in rates.items():
        ref = rates[(k, base_t)][1]
        dl = max(abs(x - y) for x, y in zip(losses[(k, t)], losses[(k, base_t)]))
        print(f"{k:22s} threads {t}  best {best:7.1f}  median {median:7.1f} samples/s  "
              f"median vs threads {base_t}: {median / ref:5.2f}x  max |loss - loss(threads {base_t})| {dl:.2e}")


if __name__ == "__main__":
    main()
