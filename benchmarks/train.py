"""Training throughput on this machine: samples/s of pretraining (each variant) and fine-tuning
with the default tiny model, on in-memory frames (no decoding cost), batch 32.

    .venv/bin/python benchmarks/train.py [--steps 8] [--threads 2]

Prints the best and the median samples/s over the steps after the first (the best is the least
disturbed by other processes on a shared machine, as timeit's minimum), and ratios to lada.
``finetune/l1`` trains every parameter with augmentation; ``finetune/l1 default`` is the default
profile's fine-tuning (``finetune.freeze: text``, ``finetune.augment.enabled: false``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--variants", default="lada,no_scl,no_aw,clip_rt")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from train_fixtures import FinetuneItems, PretrainItems
    from lada.train import FinetuneConfig, PretrainConfig, finetune, pretrain
    common = dict(batch_size=a.batch, steps=a.steps, eval_every=10**6, eval_batches=1, checkpoint_every=10**6)
    rates: dict[str, float] = {}
    for variant in a.variants.split(","):
        speeds: list[float] = []
        with tempfile.TemporaryDirectory() as d:
            pretrain(PretrainConfig(variant=variant, **common), d, log_fn=lambda m, s: speeds.append(m["samples_per_s"])
                     if "samples_per_s" in m and s > 1 else None,
                     train_data=PretrainItems(4 * a.batch, size=128), heldout_data=PretrainItems(a.batch, size=128, seed=1))
        rates[f"pretrain/{variant}"] = (max(speeds), float(torch.tensor(speeds).median()))
    # the default profile fine-tunes with the text tower frozen and no augmentation (params.yaml)
    for key, model, extra in (("finetune/l1", {"chunk": 8}, {}),
                              ("finetune/l1 default", {"chunk": 8, "freeze": "text"}, {"augment": {"enabled": False}})):
        speeds = []
        with tempfile.TemporaryDirectory() as d:
            finetune(FinetuneConfig(model=model, **common, **extra), d, log_fn=lambda m, s: speeds.append(m["samples_per_s"])
                     if "samples_per_s" in m and s > 1 else None,
                     train_data=FinetuneItems(4 * a.batch, size=128, chunk=8), heldout_data=FinetuneItems(a.batch, size=128, chunk=8))
        rates[key] = (max(speeds), float(torch.tensor(speeds).median()))
    base = rates.get("pretrain/lada", (None,))[0]
    from lada.model import ModelConfig, open_clip_module
    name = ModelConfig().clip_model
    size = open_clip_module().get_model_config(name)["vision_cfg"]["image_size"]
    print(f"torch threads {a.threads}, batch {a.batch}, {a.steps} steps, images 128x128 -> {name} at {size}px")
    for k, (best, median) in rates.items():
        ratio = f"  ({best / base:.2f}x lada pretraining, best vs best)" if base else ""
        print(f"{k:22s} best {best:7.1f}  median {median:7.1f} samples/s{ratio}")


if __name__ == "__main__":
    main()
