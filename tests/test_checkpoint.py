"""Checkpoints: atomic, self-describing, weights_only-readable; SIGKILL mid-run then --resume ends
with exactly the weights and the curve of an uninterrupted run (CPU, deterministic)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from lada.train import checkpoint as C

ROOT = Path(__file__).resolve().parents[1]

RUNNER = textwrap.dedent("""
    import json, os, signal, sys
    import torch
    torch.set_num_threads(1)
    sys.path.insert(0, {tests!r})
    from train_fixtures import PretrainItems
    from lada.train import PretrainConfig, pretrain
    out, kill_at, resume, rows = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "1", sys.argv[4]
    cfg = PretrainConfig(steps=5, batch_size=8, checkpoint_every=2, eval_every=100, eval_batches=1,
                         deterministic=True, seed=5, optim={{"warmup_steps": 2, "lr": 1e-3}})
    def log(metrics, step):
        with open(rows, "a") as f:                    # what a curve writer (CSV, MLflow) receives
            f.write(json.dumps({{"step": step, **metrics}}) + "\\n")
        if step == kill_at and "L_a" in metrics:
            os.kill(os.getpid(), signal.SIGKILL)      # no clean-up, no atexit: a real crash
    pretrain(cfg, out, log_fn=log, resume=resume, train_data=PretrainItems(20, size=32, seed=2),
             heldout_data=PretrainItems(8, size=32, seed=3))
""")


def _run(script: Path, out: Path, kill_at: int, resume: bool, rows: Path) -> subprocess.Popen:
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1")
    return subprocess.Popen([sys.executable, str(script), str(out), str(kill_at), "1" if resume else "0", str(rows)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


@pytest.mark.slow   # three subprocesses importing torch/open_clip: ~100 s on the shared 2-core machine
def test_sigkill_then_resume_equals_uninterrupted_run(tmp_path):
    script = tmp_path / "runner.py"
    script.write_text(RUNNER.format(tests=str(ROOT / "tests")))
    plain = _run(script, tmp_path / "plain", kill_at=-1, resume=False, rows=tmp_path / "plain.jsonl")
    killed = _run(script, tmp_path / "killed", kill_at=3, resume=False, rows=tmp_path / "killed.jsonl")
    out_k = killed.communicate(timeout=300)[0]
    assert killed.returncode == -signal.SIGKILL, out_k
    ck = C.load(tmp_path / "killed" / "checkpoints" / "last.pt")
    assert ck["step"] == 2 and ck["sampler"]["batches"] == 2          # killed after step 3, before step 4's save
    assert not (tmp_path / "killed" / "model.pt").exists()
    resumed = _run(script, tmp_path / "killed", kill_at=-1, resume=True, rows=tmp_path / "resumed.jsonl")
    out_r = resumed.communicate(timeout=300)[0]
    out_p = plain.communicate(timeout=300)[0]
    assert resumed.returncode == 0, out_r
    assert plain.returncode == 0, out_p
    a = C.load(tmp_path / "plain" / "model.pt")
    b = C.load(tmp_path / "killed" / "model.pt")
    assert a["step"] == b["step"] == 5
    assert a["model"].keys() == b["model"].keys()
    differing = [k for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])]
    assert differing == []
    # and training did change the weights (the equality is not vacuous)
    assert not torch.equal(ck["model"]["adapter.0.weight"], a["model"]["adapter.0.weight"])
    # the curve: the resumed process replays the checkpoint's rows (steps 1-2), then recomputes step 3
    # (logged by the killed run after its last save) onwards; the rows equal the uninterrupted run's
    def rows(name, timing=False):
        out = [json.loads(line) for line in (tmp_path / name).read_text().splitlines()]
        return [{k: v for k, v in r.items() if timing or k != "samples_per_s"} for r in out]  # wall-clock
    plain_rows, resumed_rows, killed_rows = rows("plain.jsonl"), rows("resumed.jsonl"), rows("killed.jsonl")
    assert [r["step"] for r in killed_rows] == [1, 2, 3]
    assert [r["step"] for r in plain_rows] == [1, 2, 3, 4, 5, 5]                  # 5: training row, held-out row
    assert resumed_rows == plain_rows
    # steps 1-2 are the killed run's own rows, timings included (replayed, not recomputed)
    assert rows("resumed.jsonl", timing=True)[:2] == rows("killed.jsonl", timing=True)[:2]


def test_checkpoint_is_self_describing_and_weights_only(tmp_path):
    path = C.save(tmp_path / "c" / "x.pt", {"kind": "pretrain", "config": {"a": {"b": 1}}, "model": {"w": torch.ones(2)},
                                            "step": 3, "rng": C.rng_state(), "code_version": C.code_version()})
    assert not list(path.parent.glob(".*tmp*"))                       # atomic: no temp file left behind
    ck = torch.load(path, weights_only=True)
    assert ck["format"] == C.FORMAT and ck["code_version"]["lada"]
    C.set_rng_state(ck["rng"])
    C.check_config(ck, {"a": {"b": 1}}, path, "pretrain")
    with pytest.raises(ValueError, match=r"differing keys: a\.b, c"):
        C.check_config(ck, {"a": {"b": 2}, "c": 0}, path, "pretrain")
    with pytest.raises(ValueError, match="is a pretrain checkpoint"):
        C.check_config(ck, {"a": {"b": 1}}, path, "finetune")
    torch.save({"not": "ours"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a LaDA checkpoint"):
        C.load(tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        C.load(tmp_path / "missing.pt")


def test_full_training_checkpoint_has_every_part(tmp_path):
    sys.path.insert(0, str(ROOT / "tests"))
    from train_fixtures import PretrainItems
    from lada.train import PretrainConfig, pretrain
    pretrain(PretrainConfig(steps=1, batch_size=8, eval_batches=1), tmp_path, train_data=PretrainItems(8, size=32),
             heldout_data=PretrainItems(8, size=32))
    ck = C.load(tmp_path / "checkpoints" / "last.pt")
    for key in ("config", "primitive_spec", "code_version", "model", "optimizer", "scheduler", "rng", "sampler", "extra"):
        assert ck.get(key) is not None, key
    assert ck["config"]["variant"] == "lada" and ck["extra"]["window"] == 50 and len(ck["extra"]["il"]) == 1
