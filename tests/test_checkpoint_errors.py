"""Loading our checkpoints: no false "initialized randomly" notice, and a bad checkpoint given to
`lada eval` fails at once, in one line naming the file, before any episode or output."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from train_fixtures import FinetuneItems  # noqa: E402

torch.set_num_threads(1)
TINY = dict(batch_size=8, steps=1, eval_every=100, eval_batches=1, checkpoint_every=100, optim={"warmup_steps": 1})
NOTICE = "No pretrained weights loaded"


@pytest.fixture(scope="module")
def finetuned(tmp_path_factory) -> Path:
    from lada.train import FinetuneConfig, finetune
    out = tmp_path_factory.mktemp("ft")
    finetune(FinetuneConfig(model={"chunk": 4}, **TINY), out, train_data=FinetuneItems(16, chunk=4),
             heldout_data=FinetuneItems(8, chunk=4, seed=1))
    return out / "model.pt"


def test_loading_a_trained_checkpoint_prints_no_random_init_notice(finetuned, caplog):
    from lada.model import LadaModel, ModelConfig
    from lada.policy import build_model, load_policy
    with caplog.at_level(logging.WARNING):
        build_model(finetuned, "cpu")
        load_policy(finetuned)
    assert not [r for r in caplog.records if NOTICE in r.getMessage()]
    with caplog.at_level(logging.WARNING):          # a model that does start random still says so
        LadaModel(ModelConfig(chunk=4))
    assert [r for r in caplog.records if NOTICE in r.getMessage()]


class _NoRun(Exception):
    pass


@pytest.fixture
def eval_cli(tmp_path, monkeypatch):
    """`lada eval` in a project folder of its own (a 10-task LIBERO suite); opening the MLflow run
    raises _NoRun, so a call that gets that far passed every check and computed nothing."""
    from typer.testing import CliRunner

    from pipeline import tracking
    from pipeline.cli import app

    (tmp_path / "params.yaml").write_text("variants: [lada, clip_rt]\neval: {libero: {suites: [libero_object], workers: 1}}\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("LADA_ROOT", raising=False)

    def no_run(*a, **k):
        raise _NoRun()
    monkeypatch.setattr(tracking, "stage_run", no_run)

    def call(checkpoint: Path, *extra: str):
        args = ["eval", "--benchmark", "libero", "--variant", "lada", "--checkpoint", str(checkpoint),
                "--out", str(tmp_path / "out"), "--metrics", str(tmp_path / "m.json"), *extra]
        return CliRunner().invoke(app, args)
    return call


def _one_line_exit_2(result, *words: str) -> None:
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1, result.output
    for w in words:
        assert w in lines[0], (w, lines[0])


@pytest.mark.parametrize("defect", ["truncated", "random bytes", "pretrain kind", "wrong weights"])
def test_eval_refuses_a_bad_checkpoint_before_any_episode(finetuned, eval_cli, tmp_path, defect):
    bad = tmp_path / "bad.pt"
    data = finetuned.read_bytes()
    if defect == "truncated":
        bad.write_bytes(data[: len(data) // 2])
    elif defect == "random bytes":
        bad.write_bytes(np.random.default_rng(0).bytes(4096))
    else:
        ck = torch.load(finetuned, weights_only=True)
        if defect == "pretrain kind":
            ck["kind"] = "pretrain"
        else:
            ck["model"] = {k: v for k, v in list(ck["model"].items())[:-3]}
        torch.save(ck, bad)
    r = eval_cli(bad)
    _one_line_exit_2(r, str(bad))
    assert not (tmp_path / "out").exists() and not (tmp_path / "m.json").exists()


@pytest.mark.parametrize("extra, words", [
    (["--trials", "0"], ["--trials", ">= 1"]),
    (["--trials", "-2"], ["--trials", ">= 1"]),
    (["--trials", "51"], ["--trials 51", "50 init states"]),
    (["--tasks", "99"], ["libero_object", "[99]"]),
    (["--tasks", "x"], ["--tasks"]),
    (["--workers", "0"], ["--workers"]),
    (["--variant", "foo"], ["'foo'", "known"]),
    (["--variant", "lada-s1"], ["--variant lada-s1", "trained with seed 0, not 1"]),   # a replica's own seed
])
def test_eval_validates_every_argument_in_one_line(finetuned, eval_cli, tmp_path, extra, words):
    _one_line_exit_2(eval_cli(finetuned, *extra), *words)
    assert not (tmp_path / "out").exists() and not (tmp_path / "m.json").exists()


def test_eval_with_good_arguments_and_checkpoint_gets_to_the_run(finetuned, eval_cli):
    r = eval_cli(finetuned, "--trials", "2", "--tasks", "0,9")
    assert isinstance(r.exception, _NoRun), (r.output, r.exception)
    r = eval_cli(finetuned, "--trials", "2", "--variant", "lada-s0")    # the run name of its own seed
    assert isinstance(r.exception, _NoRun), (r.output, r.exception)


def test_replica_names_match_the_checkpoints_seed_for_both_evaluators(finetuned):
    """pipeline.stages.evaluate.replica, which `lada eval` and the cluster evaluator share: a
    bare name or the seed's own replica passes with the seed's tag; another seed's name fails
    naming the run, the file and both seeds; a served policy (no file) has no seed tag."""
    from pipeline.stages.evaluate import replica
    assert replica("lada", finetuned) == ("lada", 0, {"variant": "lada", "seed": "0"})
    assert replica("no_scl-s0", finetuned) == ("no_scl", 0, {"variant": "no_scl", "seed": "0"})
    assert replica("clip_rt", None) == ("clip_rt", None, {"variant": "clip_rt"})
    with pytest.raises(ValueError, match=r"--variant lada-s2: .*model\.pt was trained with seed 0, not 2"):
        replica("lada-s2", finetuned)


@pytest.mark.parametrize("command", [
    ["serve-policy", "--port", "0", "--checkpoint"],
    ["embeddings", "--frames", ".", "--checkpoint"],
])
def test_every_command_that_loads_a_checkpoint_reports_a_bad_one_in_one_line(tmp_path, command):
    """The installed `lada` entry point (pipeline.cli.app): a file that is not a checkpoint is
    one line on stderr naming it, and exit 2 (issue 40: serve-policy printed a 20-line traceback)."""
    import subprocess
    bad = tmp_path / "model.pt"
    bad.write_text("not a checkpoint\n")
    (tmp_path / "params.yaml").write_text("pretrain: {heldout_fraction: 0.1, sources: {}}\n")
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", *command, str(bad)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120,
                       env={**__import__("os").environ, "PYTHONPATH": str(Path(__file__).parents[1])})
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    ours = [ln for ln in r.stderr.splitlines() if ln.startswith("lada: ")]
    assert len(ours) == 1 and str(bad) in ours[0], r.stderr[-2000:]
    assert "Traceback" not in r.stderr
