"""DDP: 2 gloo processes under torchrun follow the loss curve of 1 process with the same global
batch (contrastive logits over the global batch via all-gather with gradients)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

RUNNER = textwrap.dedent("""
    import json, os, sys
    import torch
    torch.set_num_threads(1)
    # float64: the comparison is of the algorithm, not of rounding. The default tower's BatchNorms
    # (over 4 images a rank) make float32 gradients on these smooth fixture images differ from the
    # float64 ones by 0.5-2 % in the stem, even in one process, so float32 runs cannot agree to 1e-4.
    torch.set_default_dtype(torch.float64)
    sys.path.insert(0, {tests!r})
    from train_fixtures import PretrainItems
    from lada.train import PretrainConfig, pretrain
    out, variant = sys.argv[1], sys.argv[2]
    cfg = PretrainConfig(variant=variant, steps=4, batch_size=8, checkpoint_every=100, eval_every=100, eval_batches=1,
                         seed=1, optim={{"warmup_steps": 1, "lr": 1e-3}})
    logs = []
    pretrain(cfg, out, log_fn=lambda m, s: logs.append([s, m]), train_data=PretrainItems(24, size=32, seed=4),
             heldout_data=PretrainItems(8, size=32, seed=5), device="cpu")
    if int(os.environ.get("RANK", "0")) == 0:
        with open(os.path.join(out, "log.json"), "w") as f:
            json.dump(logs, f)
""")


def _curve(out: Path, key: str) -> list[float]:
    return [m[key] for _, m in json.loads((out / "log.json").read_text()) if key in m]


@pytest.mark.slow   # two torchrun workers + one reference process: ~60 s on the shared machine
@pytest.mark.parametrize("variant", ["lada"])
def test_two_gloo_ranks_match_one_process(tmp_path, variant):
    script = tmp_path / "runner.py"
    script.write_text(RUNNER.format(tests=str(ROOT / "tests")))
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1")
    single = subprocess.Popen([sys.executable, str(script), str(tmp_path / "one"), variant], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ddp = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29531",
                          str(script), str(tmp_path / "two"), variant], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=400)
    out1 = single.communicate(timeout=400)[0]
    assert single.returncode == 0, out1
    assert ddp.returncode == 0, ddp.stdout[-3000:] + ddp.stderr[-3000:]
    for key in ("L_a", "L_m", "L_IL", "loss", "w_IL"):
        a, b = _curve(tmp_path / "one", key), _curve(tmp_path / "two", key)
        assert len(a) == len(b) == 4, key
        assert all(abs(x - y) <= 1e-6 * max(1.0, abs(x)) for x, y in zip(a, b)), (key, a, b)
    # the curve moved (training happened), so matching it is not vacuous
    assert _curve(tmp_path / "one", "L_IL")[0] != _curve(tmp_path / "one", "L_IL")[-1]
    g1, g2 = _curve(tmp_path / "one", "grad_norm"), _curve(tmp_path / "two", "grad_norm")
    assert all(abs(x - y) <= 1e-6 * max(1.0, x) for x, y in zip(g1, g2)), (g1, g2)
