"""MimicGen's policies read what its protocol gives (Phoenix: agentview, eye-in-hand, end-effector
state): the params that turn it on agree with one another (the corpora render the wrist camera
that the fine-tunes read), a benchmark overrides ``model.inputs`` for fine-tuning only, `lada demos
--views` refuses what it cannot render, the evaluator's summary names what the policy read and
Table 2 says it, paired as Table 1. The model side is in tests/test_obs_inputs.py."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
import yaml

sys.path.insert(0, str(Path(__file__).parent))
from train_fixtures import tiny_l1_checkpoint  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _params() -> dict:
    return yaml.safe_load((ROOT / "params.yaml").read_text())


def test_every_fine_tune_that_reads_the_wrist_has_wrist_frames_in_all_its_sources():
    p = _params()
    corpora = p["demos"]["corpora"]
    base = p["model"]["inputs"]
    reading = {}
    for name, bench in p["finetune"]["benchmarks"].items():
        inputs = bench.get("inputs", p["finetune"].get("inputs", base))
        if "wrist_image" in inputs:
            reading[name] = inputs
            for source in bench["sources"]:
                views = corpora[source]["views"].split(",")
                assert "wrist_image" in views, f"finetune.benchmarks.{name} reads wrist_image; {source} renders {views}"
    # the default profile: MimicGen's policies (Table 2 and the single- vs multi-task study) read
    # both cameras and the state, as its protocol, and so do LIBERO's (Table 1's and the
    # generalization study's, which is Table 1's recipe: the wrist view paid on Table 1); the
    # one-camera twin the agentview frame and the state; pretraining reads (V_t, L_t)
    assert set(reading) >= {"mimicgen", "single_Stack", "single_StackThree", "single_Threading",
                            "libero", "goal_r0", "goal_r20", "goal_r50", "goal_counterpart"}
    assert all(set(reading[n]) == {"image", "wrist_image", "state"} for n in reading)
    assert p["finetune"]["inputs"] == ["image", "state"] and "twin" not in reading
    assert base == ["image"]
    for name, c in corpora.items():        # every corpus says what it renders (dvc.yaml's --views)
        assert set(c["views"].split(",")) <= {"image", "wrist_image"} and "image" in c["views"].split(","), name


def test_a_benchmark_overrides_model_inputs_for_fine_tuning_only(tmp_path):
    from pipeline.stages.train import _finetune_config
    p = {"seed": 0, "model": {"inputs": ["image"], "chunk": 8},
         "finetune": {"steps": 3, "benchmarks": {
             "mg": {"chunk": 4, "inputs": ["image", "wrist_image", "state"], "sources": {"a": str(tmp_path)}},
             "plain": {"sources": {"a": str(tmp_path)}}}}}
    mg = _finetune_config(p, tmp_path / "params.yaml", "lada", "mg", tmp_path / "pre.pt")
    plain = _finetune_config(p, tmp_path / "params.yaml", "lada", "plain", tmp_path / "pre.pt")
    assert mg.model.inputs == ("image", "wrist_image", "state") and mg.model.chunk == 4
    assert plain.model.inputs == ("image",) and plain.model.chunk == 8
    assert p["model"]["inputs"] == ["image"]                # the params dict is not changed


@pytest.mark.parametrize("views", ["wrist_image", "image,depth", ""])
def test_demos_refuses_views_it_cannot_render(views, tmp_path):
    from typer.testing import CliRunner
    from pipeline.cli import app
    r = CliRunner().invoke(app, ["demos", "--suite", "Stack_D0", "--views", views, "--out", str(tmp_path / "d")])
    assert r.exit_code == 2 and "--views" in r.output and "wrist_image" in r.output
    assert not (tmp_path / "d").exists()


def test_checkpoint_metadata_without_reading_the_weights(tmp_path):
    """``load(mmap=True)``, what the evaluator's questions use (its kind, its inputs, its class),
    gives the same checkpoint as a full read."""
    from lada.policy import checkpoint_inputs
    from lada.train import checkpoint as C
    path = tiny_l1_checkpoint(tmp_path / "ft")
    full, mapped = C.load(path), C.load(path, mmap=True)
    assert mapped["config"] == full["config"] and mapped["kind"] == full["kind"] == "finetune"
    assert all(torch.equal(full["model"][k], mapped["model"][k]) for k in full["model"])
    assert checkpoint_inputs(path) == ("image",)
    from pipeline.stages.evaluate import train_seed   # the evaluation summary's train_seed (issue 43)
    assert train_seed(path) == full["config"]["seed"] and isinstance(train_seed(path), int)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(Path(path).read_bytes()[:1000])        # truncated: refused, named
    with pytest.raises(C.CheckpointError, match="bad.pt"):
        C.load(bad, mmap=True)


def _summary(variant, wins, inputs):
    from lada import report as Rp
    suites = Rp.R.MIMICGEN_TASKS
    eps = {f"{s}/0/{i}": int(i < wins.get(s, 0)) for s in suites for i in range(20)}
    per = {s: {"episodes": 20, "successes": wins.get(s, 0)} for s in suites}
    return {"benchmark": "mimicgen", "variant": variant, "per_suite": per, "episodes": eps,
            "policy_inputs": inputs, "profile": "test", "commit": "abc1234", "date": "2026-12-25"}


def test_table_2_is_paired_and_names_what_each_policy_read():
    from lada import report as Rp
    metrics = [_summary("lada", {"Stack_D0": 9}, ["image", "wrist_image", "state"]),
               _summary("clip_rt", {"Stack_D0": 2}, ["image"])]
    md = Rp.build_tables(metrics, ("lada", "clip_rt"))["mimicgen"][0]
    # LaDA's 7 extra wins over the 180 paired episodes of the nine columns
    assert "LaDA − row (paired, pp)" in md and "+3.9 [" in md and "(n=180)" in md
    note = next(line for line in md.splitlines() if line.startswith("- Observations each measured policy read"))
    assert "image, wrist\\_image, state" in note or "image, wrist_image, state" in note
    rows = Rp.measured_rows(metrics, "mimicgen", Rp.R.MIMICGEN_TASKS, ("lada", "clip_rt"))
    assert rows[0].inputs == ("image", "wrist_image", "state") and rows[1].inputs == ("image",)
    # a summary written before the key existed: no note, the table still renders
    for m in metrics:
        del m["policy_inputs"]
    md = Rp.build_tables(metrics, ("lada", "clip_rt"))["mimicgen"][0]
    assert "Observations each measured policy read" not in md
