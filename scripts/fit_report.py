"""How well a fine-tuned checkpoint fits its own training split, beside its held-out split.

    python scripts/fit_report.py models/finetune/lada-mimicgen/model.pt [--batches N] [--json OUT]

Runs the fine-tuning evaluation (``lada.train.finetuning.evaluate``: L1 of the normalised action
chunk against predicting the training mean action, per action dimension) on both splits the
checkpoint's config defines, reading the frames directories its config names. A model whose
training-split ratio is as high as its held-out one under-fits (more steps or capacity may help);
one far lower on training frames over-fits (more data may help). ``--batches`` 0 (the default)
reads every frame of each split.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def fit_report(checkpoint: str | Path, batches: int = 0, batch_size: int | None = None) -> dict[str, dict[str, Any]]:
    """{"train": metrics, "heldout": metrics} of ``evaluate`` on the checkpoint's two splits, in
    batches of ``batch_size`` (default: the run's own, so its held-out figures are reproduced)."""
    from lada.policy import build_model
    from lada.train import distributed as D
    from lada.train.config import FinetuneConfig
    from lada.train.finetuning import build_datasets, evaluate
    from lada.train.normalize import ActionNormalizer
    from lada.train.objectives import FinetuneObjective

    model, ck, _ = build_model(checkpoint, "cpu")
    if ck["kind"] != "finetune":
        raise ValueError(f"{checkpoint} is a {ck['kind']} checkpoint; fit_report reads fine-tuning checkpoints")
    # every batch of each split unless told otherwise (evaluate stops when a split runs out)
    cfg = FinetuneConfig.from_dict(dict(ck["config"], eval_batches=batches if batches > 0 else 1 << 30))
    objective = FinetuneObjective(model, cfg.objective)
    # the objective's own state (CLIP-RT*'s logit scale and bias), restored as the training loop's
    # resume does: strictly, with the model's weights under their "model." prefix
    objective.load_state_dict({**{f"model.{k}": v for k, v in ck["model"].items()}, **ck["objective"]})
    if objective.family.motion_classes:      # CLIP-RT* decodes with the vocabulary its run fitted
        from lada.baselines.clip_rt import Vocabulary
        from lada.train.objectives import set_vocabulary
        set_vocabulary(objective, Vocabulary.from_dict(ck["clip_rt_vocabulary"]))
    norm = ActionNormalizer(ck["action_stats"], ck["normalization"])
    train, heldout = build_datasets(cfg, model.image_size, D.init("cpu"))
    size = batch_size or cfg.batch_size
    return {name: evaluate(objective, data, cfg, norm, size) for name, data in (("train", train), ("heldout", heldout))}


def format_report(report: dict[str, dict[str, Any]]) -> str:
    dims = list(next(iter(report.values()))["per_dim"])
    rows = ["split    entries  l1_ratio  " + "  ".join(f"{d:>7}" for d in dims)]
    for split, m in report.items():
        rows.append(f"{split:<8} {m['entries']:>7}  {m['l1_ratio']:>8.3f}  "
                    + "  ".join(f"{m['per_dim'][d]['l1_ratio']:>7.2f}" for d in dims))
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--batches", type=int, default=0, help="batches per split (0: all)")
    ap.add_argument("--json", type=Path, default=None, help="also write the metrics here")
    args = ap.parse_args(argv)
    report = fit_report(args.checkpoint, args.batches)
    print(format_report(report))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
