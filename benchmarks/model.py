"""Parameter counts of the default tiny model and the paper's ViT-L-14, and the time of one
training step (forward + backward + AdamW step of the full pretraining objective) for a batch of
64 at the tiny model's image size; plus decompose() throughput on 1 M actions.

    python benchmarks/model.py [--skip-large]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lada.losses import AdaptiveWeights, dual_path_contrastive, imitation_loss  # noqa: E402
from lada.model import LadaModel, ModelConfig, count_parameters  # noqa: E402
from lada.primitives import decompose, describe  # noqa: E402
from lada.soft_labels import soft_label_matrix  # noqa: E402


def step_time(model: LadaModel, batch: int, repeats: int) -> float:
    rng = np.random.default_rng(0)
    actions = np.concatenate([rng.uniform(-0.03, 0.03, (batch, 3)), rng.uniform(-0.3, 0.3, (batch, 3)),
                              rng.integers(0, 2, (batch, 1))], axis=1)
    p = decompose(actions, model.spec)
    desc = describe(p, model.spec)
    ids = {k: torch.as_tensor(v, dtype=torch.long) for k, v in p._asdict().items()}
    images = torch.randint(0, 256, (batch, model.image_size, model.image_size, 3), dtype=torch.uint8)
    instr = [f"task {i % 10}" for i in range(batch)]
    opt = torch.optim.AdamW(model.trainable_parameters(), lr=1e-4)
    aw = AdaptiveWeights(100)
    times = []
    warmup = 3
    for _ in range(repeats + warmup):
        t0 = time.perf_counter()
        A = model.action_embedding(model.preprocess(images), model.tokenize(instr))
        P = model.encode_descriptions(desc)
        S = soft_label_matrix(ids["translation"], ids["rotation"], ids["gripper"])
        cl = dual_path_contrastive(A, P, S, 0.07, 1.0)["L_CL"]
        il = imitation_loss(model.primitive_logits(A), ids)
        w_il, w_cl = aw.update(il.item(), cl.item())
        opt.zero_grad(set_to_none=True)
        (w_cl * cl + w_il * il).backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[warmup:]))     # the first steps pay allocator and kernel warm-up


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--skip-large", action="store_true", help="skip building ViT-L-14 (~430 M parameters)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.manual_seed(0)
    out: dict[str, object] = {"torch_threads": torch.get_num_threads()}
    tiny = LadaModel(ModelConfig())
    out["tiny"] = {"params": count_parameters(tiny), "image_size": tiny.image_size,
                   "step_s_batch64": round(step_time(tiny, 64, args.repeats), 4)}
    a = np.random.default_rng(0).uniform(-0.04, 0.04, (1_000_000, 7))
    t0 = time.perf_counter()
    decompose(a)
    out["decompose_1M_s"] = round(time.perf_counter() - t0, 4)
    if not args.skip_large:
        t0 = time.perf_counter()
        large = LadaModel(ModelConfig(clip_model="ViT-L-14"))
        out["paper_ViT-L-14"] = {"params": count_parameters(large), "image_size": large.image_size,
                                 "build_s": round(time.perf_counter() - t0, 1)}
        del large
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
