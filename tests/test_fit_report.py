"""scripts/fit_report.py: a fine-tuned checkpoint evaluated on its training and held-out splits."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(ROOT / "scripts"))
from train_fixtures import write_frames  # noqa: E402

from fit_report import fit_report, format_report, main  # noqa: E402
from lada.data.frames import FinetuneDataset  # noqa: E402
from lada.train import FinetuneConfig, finetune  # noqa: E402

torch.set_num_threads(1)


@pytest.mark.parametrize("objective", ["l1", "clip_rt"])
def test_fit_report_reproduces_the_runs_heldout_metrics_and_covers_both_splits(tmp_path, capsys, objective):
    write_frames(tmp_path / "frames", episodes=8, steps=6)
    src = {"fixture": str(tmp_path / "frames")}
    cfg = FinetuneConfig(model={"chunk": 3}, steps=3, batch_size=4, eval_every=100, eval_batches=100,
                         checkpoint_every=100, heldout_fraction=0.3, sources=src, optim={"warmup_steps": 1},
                         augment={"enabled": False}, objective=objective)
    run = finetune(cfg, tmp_path / "ft")
    report = fit_report(tmp_path / "ft" / "model.pt")
    # the held-out split is evaluated as the run itself did at its end, to the last bit
    assert report["heldout"]["l1"] == run["heldout"]["l1"]
    assert report["heldout"]["per_dim"] == run["heldout"]["per_dim"]
    # the two splits together hold every valid action entry of the frames, each once
    everything = FinetuneDataset(src, image_size=64, chunk=3, heldout_fraction=0.0)
    # (CLIP-RT* is scored on each chunk's first action: one entry per frame and dimension)
    valid = sum(int(it["mask"].sum() if objective == "l1" else it["mask"][0]) for it in everything) * 7
    assert report["train"]["entries"] + report["heldout"]["entries"] == valid
    assert report["train"]["entries"] > report["heldout"]["entries"] > 0
    assert np.isfinite(report["train"]["l1_ratio"])
    table = format_report(report)
    assert table.splitlines()[1].startswith("train") and table.splitlines()[2].startswith("heldout")
    assert main([str(tmp_path / "ft" / "model.pt"), "--batches", "1", "--json", str(tmp_path / "r.json")]) == 0
    assert "gripper" in capsys.readouterr().out and (tmp_path / "r.json").is_file()


def test_fit_report_refuses_a_pretraining_checkpoint(tmp_path):
    from lada.train import PretrainConfig, pretrain
    write_frames(tmp_path / "frames", episodes=4, steps=6)
    pretrain(PretrainConfig(steps=1, batch_size=4, eval_batches=1, checkpoint_every=100, heldout_fraction=0.3,
                            sources={"fixture": str(tmp_path / "frames")}, shuffle_buffer=8,
                            optim={"warmup_steps": 1}), tmp_path / "pre")
    with pytest.raises(ValueError, match=r"pre/model.pt is a pretrain checkpoint"):
        fit_report(tmp_path / "pre" / "model.pt")
