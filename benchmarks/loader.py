"""Training step fed by the real loader vs the same step fed by batches already in memory.

Builds a small labelled frames directory (scripted RLDS -> ingest -> label, JPEG at the model's
input size), then times pretraining steps of the default tiny model (imitation loss on the
primitive heads) (a) pulling batches from ``PretrainDataset`` through a DataLoader with
``--workers`` workers (0: decoding in the training process, the default of ``RunConfig.num_workers``)
and (b) from a list of pre-collated batches. Target: (a) / (b) <= 1.1.

This machine's speed drifts by 20-40 % between runs of a minute, so (a) and (b) are measured in
alternating rounds of ``--steps`` steps each and the ratio is total (a) time over total (b) time;
the per-round ratios are printed too.

    .venv/bin/python benchmarks/loader.py [--rounds 6] [--steps 10] [--batch 32] [--workers 0]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def build_frames(root: Path, episodes: int, size: int) -> str:
    from lada.data.ingest import IngestConfig, ingest
    from lada.data.label import label_frames
    from lada.data.oxe import get_entry
    from lada.data.rlds import RldsWriter

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:size, 0:size]
    with RldsWriter(root / "src", "bench", episodes_per_shard=20, image_encoding="jpeg") as w:
        for i in range(episodes):
            T = 40
            # smooth images (JPEG sizes like rendered scenes, not like noise)
            base = ((xx[None] + yy[None] * 0.5 + np.arange(T)[:, None, None] * 3 + i * 7) % 256)
            img = np.stack([base, (base * 0.7) % 256, (255 - base)], -1).astype(np.uint8)
            act = rng.uniform(-1, 1, (T, 7)).astype(np.float32)
            w.write_episode({"steps": {"observation": {"image": img}, "action": act,
                                       "language_instruction": f"task {i % 5}"}})
    ingest(root / "src" / "bench" / "1.0.0", get_entry("libero_sim"), root / "frames",
           cfg=IngestConfig(rows_per_group=256))
    label_frames(root / "frames", root / "labelled", figure=False)
    return str(root / "labelled")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--steps", type=int, default=10, help="steps of each kind per round")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=120)
    args = ap.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    from lada.data.frames import PretrainDataset, collate
    from lada.losses import imitation_loss
    from lada.model import LadaModel

    model = LadaModel()
    opt = torch.optim.AdamW(model.trainable_parameters(), lr=1e-4)

    def step(batch: dict) -> None:
        pixels = model.preprocess(batch["image"])
        tokens = model.tokenize(batch["instruction"])
        A = model.action_embedding(pixels, tokens)
        loss = imitation_loss(model.primitive_logits(A),
                              {k: batch[k] for k in ("translation", "rotation", "gripper")})
        opt.zero_grad()
        loss.backward()
        opt.step()

    with tempfile.TemporaryDirectory() as tmp:
        src = build_frames(Path(tmp), args.episodes, model.image_size)
        ds = PretrainDataset({"bench": src}, None, image_size=model.image_size, seed=0, shuffle_buffer=512)
        loader = DataLoader(ds, batch_size=args.batch, num_workers=args.workers, collate_fn=collate,
                            persistent_workers=args.workers > 0, prefetch_factor=4 if args.workers else None)
        it = iter(loader)
        cached = [next(it) for _ in range(args.steps)]          # also warms the workers up
        need = (args.rounds + 1) * args.steps * args.batch
        assert args.episodes * 40 >= need, "one epoch must cover every timed loader step"
        step(cached[0])                                         # warm up the model
        # Steady state: keep pulling from the same iterator, as a training loop does. (A fresh
        # ``iter(loader)`` restarts the epoch and refills the shuffle buffer: a once-per-epoch
        # cost that a short benchmark would otherwise charge to every step.)
        t_mem, t_load, rounds = 0.0, 0.0, []
        for _ in range(args.rounds):
            t0 = time.perf_counter()
            for b in cached:
                step(b)
            m = time.perf_counter() - t0
            t0 = time.perf_counter()
            for _ in range(args.steps):
                step(next(it))
            lo = time.perf_counter() - t0
            t_mem, t_load = t_mem + m, t_load + lo
            rounds.append(lo / m)
    n = args.rounds * args.steps
    print(f"tiny model, batch {args.batch}, {args.rounds} rounds x {args.steps} steps each way, "
          f"{args.workers} loader workers")
    print("per-round ratios: " + " ".join(f"{r:.3f}" for r in rounds))
    print(f"in-memory batches: {t_mem / n * 1e3:.1f} ms/step; real loader: "
          f"{t_load / n * 1e3:.1f} ms/step; ratio {t_load / t_mem:.3f} (target <= 1.1)")


if __name__ == "__main__":
    main()
