"""Training: every variant's step reaches every trainable parameter, the non-finite guard, the
augmentation, the schedule, the batch stream, configs, and end-to-end pretrain/finetune runs."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from train_fixtures import FinetuneItems, PretrainItems  # noqa: E402

from lada.train import FinetuneConfig, PretrainConfig, finetune, pretrain  # noqa: E402
from lada.train.augment import augment, center_crop, hsv_to_rgb, rgb_to_hsv  # noqa: E402
from lada.train.config import AugmentConfig, diff_keys  # noqa: E402
from lada.train.data import BatchStream, collate  # noqa: E402
from lada.train.loop import NonFiniteError, lr_factor  # noqa: E402
from lada.train.finetuning import ACTION_DIMS  # noqa: E402
from lada.train.normalize import compute_stats  # noqa: E402

torch.set_num_threads(1)
TINY = dict(batch_size=8, eval_every=100, eval_batches=2, checkpoint_every=100, optim={"warmup_steps": 1})


@pytest.mark.parametrize("variant", ["lada", "no_scl", "no_aw", "clip_rt"])
def test_one_step_of_each_variant_reaches_every_trainable_parameter(variant):
    from lada.model import LadaModel
    from lada.train.objectives import LossWeighting, PretrainObjective
    from lada.train.pretraining import _collate
    torch.manual_seed(0)
    cfg = PretrainConfig(variant=variant, **TINY)
    obj = PretrainObjective(LadaModel(cfg.model, cfg.spec()), cfg)
    ds = PretrainItems(8)
    vocab = None
    if variant == "clip_rt":
        from lada.train.clip_rt_vocab import fit_training_vocabulary
        from lada.train.objectives import set_vocabulary
        vocab = fit_training_vocabulary(ds, None, 0.0)
        set_vocabulary(obj, vocab)
    batch = _collate([ds[i] for i in range(8)], motion=vocab)
    images = augment(batch["image"], cfg.augment, torch.Generator().manual_seed(0))
    opt = torch.optim.SGD([p for p in obj.parameters() if p.requires_grad], lr=0.1)
    # Two steps: the ModifiedResNet tower zero-initialises the last BatchNorm scale of each
    # residual branch, so the branch's other weights get gradient from the second step on.
    for _ in range(2):
        opt.zero_grad()
        terms = obj(images, batch)
        expected = {"L_CL"} if variant == "clip_rt" else {"L_a", "L_m", "L_CL", "L_IL", "H_S"}
        assert set(terms) == expected
        weighting = LossWeighting(cfg)
        w_il, w_cl = weighting(float(terms["L_IL"].item()) if "L_IL" in terms else 0.0, terms["L_CL"].item())
        if variant == "no_aw":
            assert (w_il, w_cl) == (0.5, 0.5)
        elif variant != "clip_rt":
            assert math.isclose(w_il, terms["L_IL"].item() / (terms["L_IL"].item() + terms["L_CL"].item()),
                                rel_tol=1e-6)
        total = w_cl * terms["L_CL"] + (w_il * terms["L_IL"] if "L_IL" in terms else 0)
        total.backward()
        opt.step()
    trainable = [(n, p) for n, p in obj.named_parameters() if p.requires_grad]
    assert len(trainable) > 20
    no_grad = [n for n, p in trainable if p.grad is None or not p.grad.abs().sum() > 0]
    assert no_grad == [], f"{variant}: no gradient reaches {no_grad}"
    frozen = {n.split(".")[1] for n, p in obj.named_parameters() if not p.requires_grad and n.startswith("model.")}
    assert "action_head" in frozen                       # pretraining never trains the action head


def test_no_scl_uses_hard_targets_and_lada_soft():
    from lada.soft_labels import hard_label_matrix, soft_label_matrix
    t, r, g = torch.tensor([0, 0, 1]), torch.tensor([2, 2, 2]), torch.tensor([1, 0, 1])
    assert hard_label_matrix(t, r, g)[0].tolist() == [1, 0, 0]
    assert soft_label_matrix(t, r, g)[0, 1].item() == pytest.approx(2 / 3)


def test_pretrain_end_to_end_logs_and_metrics(tmp_path):
    logs = []
    cfg = PretrainConfig(steps=2, **TINY)
    m = pretrain(cfg, tmp_path, log_fn=lambda d, s: logs.append((s, d)), train_data=PretrainItems(24),
                 heldout_data=PretrainItems(16, seed=1))
    step_logs = [d for s, d in logs if "L_a" in d]
    assert [s for s, d in logs if "L_a" in d] == [1, 2]
    for key in ("L_a", "L_m", "L_IL", "w_IL", "w_CL", "lr", "grad_norm", "samples_per_s"):
        assert all(math.isfinite(d[key]) for d in step_logs), key
    h = m["heldout"]
    for k in ("translation", "rotation", "gripper"):
        assert 0 <= h["primitive_accuracy"][k] <= 1 and 0 < h["majority_accuracy"][k] <= 1
    assert 0 <= h["retrieval_accuracy"] <= 1 and h["samples"] == 16
    assert (tmp_path / "checkpoints" / "last.pt").is_file() and (tmp_path / "model.pt").is_file()


def test_heldout_balanced_accuracy_scores_a_constant_predictor_at_chance(tmp_path, monkeypatch):
    """Every head predicting class 0: plain accuracy = class 0's share, balanced accuracy = the
    mean recall over the classes present = 1/C_present if class 0 is among them, else 0."""
    from lada.model import LadaModel

    def always_zero(self, A):
        sizes = self.spec.sizes()
        return {n: torch.nn.functional.one_hot(torch.zeros(len(A), dtype=torch.long), sizes[n]).float()
                for n in ("translation", "rotation", "gripper")}

    monkeypatch.setattr(LadaModel, "primitive_logits", always_zero)
    held = PretrainItems(40, seed=3)
    h = pretrain(PretrainConfig(steps=1, **{**TINY, "eval_batches": 5}), tmp_path, train_data=PretrainItems(8),
                 heldout_data=held)["heldout"]
    assert h["samples"] == 40
    for n, ids in held.ids.items():
        classes = np.unique(ids)
        assert h["balanced_chance"][n] == pytest.approx(1 / len(classes))
        assert h["primitive_accuracy"][n] == pytest.approx(np.mean(ids == 0))
        assert h["balanced_accuracy"][n] == pytest.approx(1 / len(classes) if 0 in classes else 0.0)
    assert len(np.unique(held.ids["translation"])) > 1            # the check is not vacuous


def test_clip_rt_pretrain_reports_group_and_primitive_accuracy(tmp_path):
    from lada.baselines.clip_rt import GROUPS, Vocabulary, is_noop
    from lada.train.clip_rt_vocab import fit_training_vocabulary
    train, held = PretrainItems(16), PretrainItems(8, seed=1)
    m = pretrain(PretrainConfig(variant="clip_rt", steps=1, **TINY), tmp_path, train_data=train, heldout_data=held)
    h = m["heldout"]
    assert 0 <= h["class_accuracy"] <= 1 and set(h["primitive_accuracy"]) == {"translation", "rotation", "gripper"}
    g = h["motion_groups"]
    assert g["frames"] == int((~is_noop(held.actions, held.prev)).sum()) > 0
    assert set(g["group_accuracy"]) == set(GROUPS) and all(0 <= x <= 1 for x in g["group_accuracy"].values())
    assert g["gripper_accuracy"] == g["group_accuracy"]["gripper"]
    closed = (held.actions[~is_noop(held.actions, held.prev), 6] > 0.5).mean()
    assert g["group_majority"]["gripper"] == pytest.approx(max(closed, 1 - closed))
    # the vocabulary the run fitted to its training items is the checkpoint's
    ck = torch.load(tmp_path / "model.pt", weights_only=True)
    assert Vocabulary.from_dict(ck["clip_rt_vocabulary"]) == fit_training_vocabulary(train, None, 0.0)


def test_nonfinite_loss_stops_before_the_optimizer_step(tmp_path):
    data = FinetuneItems(8, chunk=4, nan_at=3)
    stats = compute_stats(FinetuneItems(8, chunk=4).chunks.reshape(-1, 7))
    cfg = FinetuneConfig(model={"chunk": 4}, steps=3, **TINY)
    with pytest.raises(NonFiniteError, match=r"step 1: non-finite loss term L1"):
        finetune(cfg, tmp_path, train_data=data, heldout_data=FinetuneItems(8, chunk=4), action_stats=stats)
    assert not (tmp_path / "checkpoints" / "last.pt").exists()


def test_nonfinite_gradient_names_step_and_parameter(tmp_path, monkeypatch):
    from lada.train import objectives
    forward = objectives.PretrainObjective.forward
    calls = []

    def poisoned(self, images, batch):
        terms = forward(self, images, batch)
        calls.append(1)
        if len(calls) == 2:    # step 2: finite loss, NaN gradient
            terms["L_IL"].register_hook(lambda g: g * float("nan"))
        return terms

    monkeypatch.setattr(objectives.PretrainObjective, "forward", poisoned)
    before = {}
    with pytest.raises(NonFiniteError, match=r"step 2: non-finite gradient .* in model\."):
        pretrain(PretrainConfig(steps=3, **dict(TINY, checkpoint_every=1)), tmp_path,
                 log_fn=lambda d, s: before.setdefault(s, d), train_data=PretrainItems(16),
                 heldout_data=PretrainItems(8))
    assert list(before) == [1]                  # step 2 never logged: no optimizer step was taken
    from lada.train import checkpoint as C
    assert C.load(tmp_path / "checkpoints" / "last.pt")["step"] == 1


def test_finetune_end_to_end_and_resume_refuses_other_config(tmp_path):
    cfg = FinetuneConfig(model={"chunk": 4}, steps=2, **TINY)
    m = finetune(cfg, tmp_path, train_data=FinetuneItems(16, chunk=4), heldout_data=FinetuneItems(8, chunk=4, seed=1))
    h = m["heldout"]
    assert h["l1"] > 0 and h["l1_mean_action"] > 0
    # the per-dimension errors reconcile with the totals: l1 is their mean, l1_ratio their sums' ratio
    dims = h["per_dim"]
    assert list(dims) == list(ACTION_DIMS)
    assert sum(d["l1"] for d in dims.values()) / 7 == pytest.approx(h["l1"], rel=1e-9)
    assert sum(d["l1_mean_action"] for d in dims.values()) / 7 == pytest.approx(h["l1_mean_action"], rel=1e-9)
    assert sum(d["l1"] for d in dims.values()) / sum(d["l1_mean_action"] for d in dims.values()) == \
        pytest.approx(h["l1_ratio"], rel=1e-9)
    assert len({d["l1"] for d in dims.values()}) > 1          # seven different errors, not one copied
    other = FinetuneConfig(model={"chunk": 4}, steps=2, **dict(TINY, optim={"warmup_steps": 1, "lr": 1e-2}))
    with pytest.raises(ValueError, match=r"differing keys: optim\.lr"):
        finetune(other, tmp_path, resume=True, train_data=FinetuneItems(16, chunk=4), heldout_data=FinetuneItems(8, chunk=4))


def test_finetune_from_pretrained_loads_encoder_and_checks_model(tmp_path):
    pretrain(PretrainConfig(steps=1, **TINY), tmp_path / "pre", train_data=PretrainItems(8), heldout_data=PretrainItems(8))
    ck = torch.load(tmp_path / "pre" / "model.pt", weights_only=True)
    cfg = FinetuneConfig(model={"chunk": 4}, steps=1, pretrained=str(tmp_path / "pre" / "model.pt"), **TINY)
    finetune(cfg, tmp_path / "ft", train_data=FinetuneItems(8, chunk=4), heldout_data=FinetuneItems(8, chunk=4))
    ft = torch.load(tmp_path / "ft" / "checkpoints" / "last.pt", weights_only=True)
    assert ft["pretrained_from"]["step"] == 1
    # fine-tuning moved the weights away from the pretrained ones but started from them (not random)
    w = "film.proj.bias"
    assert torch.allclose(ck["model"][w], ft["model"][w], atol=0.05) and not torch.equal(ck["model"][w], ft["model"][w])
    bad = FinetuneConfig(model={"chunk": 4, "hidden_dim": 64}, steps=1, pretrained=str(tmp_path / "pre" / "model.pt"), **TINY)
    with pytest.raises(ValueError, match="hidden_dim"):
        finetune(bad, tmp_path / "ft2", train_data=FinetuneItems(8, chunk=4), heldout_data=FinetuneItems(8, chunk=4))


def test_augment_matches_hsv_reference_and_is_seeded():
    import matplotlib.colors as mc
    x = torch.rand(2, 3, 5, 7)
    ref = mc.rgb_to_hsv(x.permute(0, 2, 3, 1).numpy())
    assert np.allclose(rgb_to_hsv(x).permute(0, 2, 3, 1).numpy(), ref, atol=1e-5)
    assert torch.allclose(hsv_to_rgb(rgb_to_hsv(x)), x, atol=1e-5)
    imgs = torch.randint(0, 256, (4, 32, 32, 3), dtype=torch.uint8)
    cfg = AugmentConfig()
    a = augment(imgs, cfg, torch.Generator().manual_seed(1))
    assert a.dtype == torch.uint8 and a.shape == imgs.shape
    assert torch.equal(a, augment(imgs, cfg, torch.Generator().manual_seed(1)))
    assert not torch.equal(a, augment(imgs, cfg, torch.Generator().manual_seed(2)))
    # two ranks' halves of a global batch augment like the whole batch in one process
    halves = torch.cat([augment(imgs[:2], cfg, torch.Generator().manual_seed(1), (0, 4)),
                        augment(imgs[2:], cfg, torch.Generator().manual_seed(1), (2, 4))])
    assert torch.equal(halves, a)
    off = AugmentConfig(crop_scale=1.0, brightness=0.0, contrast=(1.0, 1.0), saturation=(1.0, 1.0), hue=0.0)
    assert torch.equal(augment(imgs, off), imgs)
    assert torch.equal(center_crop(imgs, 1.0), imgs) and center_crop(imgs, 0.9).shape == imgs.shape


def test_lr_schedule_warmup_then_cosine():
    f = [lr_factor(s, 10, 100, 0.1) for s in range(100)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(f[10:], f[11:]))
    assert lr_factor(100, 10, 100, 0.1) == pytest.approx(0.1)


def test_batch_stream_shards_and_resumes():
    ds = PretrainItems(10)
    one = BatchStream(ds, 4, seed=3)
    full = [next(one)["action"] for _ in range(6)]                   # crosses epoch boundaries
    r0, r1 = BatchStream(ds, 4, 0, 2, seed=3), BatchStream(ds, 4, 1, 2, seed=3)
    for b in full[:3]:
        assert torch.equal(torch.cat([next(r0)["action"], next(r1)["action"]]), b)
    resumed = BatchStream(ds, 4, seed=3)
    resumed.load_state_dict({"batches": 4, "epoch": 0})
    assert torch.equal(next(resumed)["action"], full[4])


def test_configs_validate_and_round_trip():
    cfg = PretrainConfig(variant="no_aw", steps=5, optim={"lr": 1e-3})
    again = PretrainConfig.from_dict(cfg.to_dict())
    assert again == cfg and diff_keys(cfg.to_dict(), again.to_dict()) == []
    assert diff_keys(cfg.to_dict(), PretrainConfig(variant="no_aw", steps=6).to_dict()) == ["optim.lr", "steps"]
    with pytest.raises(ValueError, match="variant"):
        PretrainConfig(variant="nope")
    with pytest.raises(ValueError, match=r"unknown PretrainConfig keys \['bogus'\]"):
        PretrainConfig.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match="task_ratio"):
        FinetuneConfig(task_ratio=1.5)
    assert collate([{"a": torch.zeros(2), "s": "x"}] * 3)["a"].shape == (3, 2)


def test_stages_train_from_frames_directories(tmp_path):
    """The real datasets (lada.data.frames) through the stage commands and params sections."""
    import json

    import yaml

    from pipeline.stages import train as stage
    from train_fixtures import write_frames
    write_frames(tmp_path / "frames", episodes=8, steps=6)
    run = dict(batch_size=4, steps=2, eval_every=100, eval_batches=2, checkpoint_every=1, heldout_fraction=0.3,
               optim={"warmup_steps": 1})
    params = {"model": {"chunk": 4}, "primitives": {},
              "pretrain": dict(run, sources={"fixture": str(tmp_path / "frames")}, shuffle_buffer=8,
                               variants={"no_aw": {"fixed_weights": [0.3, 0.7]}}),
              "finetune": dict(run, benchmarks={"fix": {"sources": {"fixture": str(tmp_path / "frames")}, "chunk": 3}},
                               task_ratio=0.5, freeze="text", augment={"enabled": False})}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    stage.pretrain(variant="no_aw", params=tmp_path / "params.yaml", out=tmp_path / "pre",
                   metrics=tmp_path / "m" / "pretrain@no_aw.json", curves=None, resume=False, log_every=1)
    m = json.loads((tmp_path / "m" / "pretrain@no_aw.json").read_text())
    assert set(m["heldout"]["primitive_accuracy"]) == {"translation", "rotation", "gripper"}
    assert m["train"]["w_CL"] == 0.7 and m["heldout"]["samples"] > 0
    stage.finetune(variant="no_aw", benchmark="fix", params=tmp_path / "params.yaml", pretrained=tmp_path / "pre" / "model.pt",
                   out=tmp_path / "ft", metrics=tmp_path / "m" / "ft.json", curves=None, resume=False, log_every=1)
    f = json.loads((tmp_path / "m" / "ft.json").read_text())
    assert f["heldout"]["l1"] > 0 and f["heldout"]["l1_mean_action"] > 0 and f["heldout"]["chunk_positions"] == 3
    ck = torch.load(tmp_path / "ft" / "model.pt", weights_only=True)
    assert ck["config"]["pretrained"] == str(tmp_path / "pre" / "model.pt") and ck["model"]["action_head.4.bias"].shape == (21,)
    # finetune.freeze overrides model.freeze for fine-tuning only: the text tower left as pretrained
    pre = torch.load(tmp_path / "pre" / "model.pt", weights_only=True)
    assert ck["config"]["model"]["freeze"] == "text" and pre["config"]["model"]["freeze"] == "none"
    assert torch.equal(ck["model"]["clip.token_embedding.weight"], pre["model"]["clip.token_embedding.weight"])
    assert not torch.equal(ck["model"]["action_norm.running_mean"], pre["model"]["action_norm.running_mean"])
    assert ck["config"]["augment"]["enabled"] is False
    # both checkpoints are MLflow models of their runs (external: the bytes stay in models/)
    import os

    from mlflow import MlflowClient
    from pipeline.tracking import _experiment_id
    uri = os.environ["MLFLOW_TRACKING_URI"]
    found = {m.name: m for m in MlflowClient(uri).search_logged_models([_experiment_id(uri)])}
    model = found["finetune-no_aw-fix"]
    assert model.tags["lada.checkpoint"] == str(tmp_path / "ft" / "model.pt")
    assert model.params["model.chunk"] == "3" and "pretrain-no_aw" in found
    assert {m.key for m in model.metrics} >= {"heldout.l1", "heldout.l1_mean_action"}   # the run's keys
    # resuming the finished run with the same params is a no-op that re-evaluates
    stage.finetune(variant="no_aw", benchmark="fix", params=tmp_path / "params.yaml", pretrained=tmp_path / "pre" / "model.pt",
                   out=tmp_path / "ft", metrics=tmp_path / "m" / "ft2.json", curves=None, resume=True, log_every=1)
    again = json.loads((tmp_path / "m" / "ft2.json").read_text())
    assert again["heldout"] == f["heldout"] and again["train"]["L1"] == f["train"]["L1"]


def test_a_seed_replica_trains_its_variant_with_its_seed_under_its_own_run_name(tmp_path, monkeypatch):
    """`lada pretrain --variant no_aw-s3` and `lada finetune --variant no_aw-s3` (params runs): the
    variant's objective and overrides, seed 3 in place of the top-level seed, and the run name on
    every output (models/<stage>/no_aw-s3..., reports/metrics/<stage>@no_aw-s3...) and MLflow run,
    tagged with the variant and seed that the UI groups by; a malformed run name fails first."""
    import json
    import os

    import typer
    import yaml
    from mlflow import MlflowClient

    from pipeline.stages import train as stage
    from pipeline.tracking import _experiment_id
    from train_fixtures import write_frames
    write_frames(tmp_path / "frames", episodes=6, steps=5)
    src = {"fixture": str(tmp_path / "frames")}
    run = dict(batch_size=4, steps=1, eval_every=100, eval_batches=1, checkpoint_every=100, heldout_fraction=0.3,
               optim={"warmup_steps": 1})
    params = {"seed": 0, "model": {"chunk": 2}, "primitives": {},
              "pretrain": dict(run, sources=src, shuffle_buffer=8, variants={"no_aw": {"fixed_weights": [0.3, 0.7]}}),
              "finetune": dict(run, benchmarks={"fix": {"sources": src}}, freeze="text", augment={"enabled": False})}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(typer.Exit):
        stage.pretrain(variant="no_aw-sx", params=tmp_path / "params.yaml", out=None, metrics=None, curves=None,
                       resume=False, log_every=100)
    stage.pretrain(variant="no_aw-s3", params=tmp_path / "params.yaml", out=None, metrics=None, curves=None,
                   resume=False, log_every=100)
    pre = torch.load(tmp_path / "models/pretrain/no_aw-s3/model.pt", weights_only=True)
    assert pre["config"]["seed"] == 3 and pre["config"]["variant"] == "no_aw"
    assert json.loads((tmp_path / "reports/metrics/pretrain@no_aw-s3.json").read_text())["train"]["w_CL"] == 0.7
    stage.finetune(variant="no_aw-s3", benchmark="fix", params=tmp_path / "params.yaml", pretrained=None, out=None,
                   metrics=None, curves=None, resume=False, log_every=100)
    ft = torch.load(tmp_path / "models/finetune/no_aw-s3-fix/model.pt", weights_only=True)
    assert ft["config"]["seed"] == 3 and ft["config"]["pretrained"] == "models/pretrain/no_aw-s3/model.pt"
    assert (tmp_path / "reports/metrics/finetune@no_aw-s3-fix.json").is_file()
    uri = os.environ["MLFLOW_TRACKING_URI"]
    runs = {r.info.run_name: r for r in MlflowClient(uri).search_runs([_experiment_id(uri)])}
    for name in ("pretrain@no_aw-s3", "finetune@no_aw-s3-fix"):
        assert (runs[name].data.tags["variant"], runs[name].data.tags["seed"]) == ("no_aw", "3")
        assert runs[name].data.params["seed"] == "3"


def test_finetune_stage_runs_several_benchmarks_in_one_process(tmp_path, monkeypatch):
    """`lada finetune --benchmark a,b` (the finetune_study@<v> stages): each benchmark is its own
    run with its own folder and metrics JSON, as if run alone; bad names fail before any training."""
    import json

    import typer
    import yaml

    from pipeline.stages import train as stage
    from train_fixtures import write_frames
    write_frames(tmp_path / "frames", episodes=6, steps=5)
    src = {"fixture": str(tmp_path / "frames")}
    run = dict(batch_size=4, steps=2, eval_every=100, eval_batches=1, checkpoint_every=100, heldout_fraction=0.3,
               optim={"warmup_steps": 1})
    params = {"model": {"chunk": 4}, "primitives": {},
              "finetune": dict(run, benchmarks={"a": {"sources": src, "chunk": 3}, "b": {"sources": src, "chunk": 2}},
                               freeze="text", augment={"enabled": False})}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    monkeypatch.chdir(tmp_path)
    kw = dict(variant="scratch", params=tmp_path / "params.yaml", pretrained=None, curves=None, resume=False,
              log_every=100)
    with pytest.raises(typer.BadParameter, match=r"\['c'\].*has \['a', 'b'\]"):
        stage.finetune(benchmark="a,c", out=None, metrics=None, **kw)
    with pytest.raises(typer.BadParameter, match="single --benchmark"):
        stage.finetune(benchmark="a,b", out=tmp_path / "x", metrics=None, **kw)
    assert not (tmp_path / "models").exists()
    stage.finetune(benchmark="a,b", out=None, metrics=None, **kw)
    for name, chunk in (("a", 3), ("b", 2)):
        m = json.loads((tmp_path / "reports/metrics" / f"finetune@scratch-{name}.json").read_text())
        assert m["heldout"]["chunk_positions"] == chunk and m["steps"] == 2
        ck = torch.load(tmp_path / "models/finetune" / f"scratch-{name}" / "model.pt", weights_only=True)
        assert ck["config"]["model"]["chunk"] == chunk


def test_params_seed_and_lada_seed_reach_training(tmp_path, monkeypatch):
    """params ``seed`` and ``$LADA_SEED`` are the run's seed: two seeds train different weights,
    the same seed identical ones (the Prefect ``seeds`` option relies on it)."""
    import yaml

    from pipeline.stages import train as stage
    from train_fixtures import write_frames
    write_frames(tmp_path / "frames", episodes=4, steps=4)
    run = dict(batch_size=4, steps=1, eval_every=100, eval_batches=1, checkpoint_every=100, heldout_fraction=0.3,
               optim={"warmup_steps": 1})
    params = {"seed": 3, "model": {"chunk": 2}, "primitives": {},
              "pretrain": dict(run, sources={"fixture": str(tmp_path / "frames")}, shuffle_buffer=8)}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    monkeypatch.delenv("LADA_SEED", raising=False)

    def weights(name: str, seed: str | None) -> dict:
        if seed is None:
            monkeypatch.delenv("LADA_SEED", raising=False)
        else:
            monkeypatch.setenv("LADA_SEED", seed)
        stage.pretrain(variant="lada", params=tmp_path / "params.yaml", out=tmp_path / name,
                       metrics=tmp_path / f"{name}.json", curves=None, resume=False,
                       log_every=100)
        ck = torch.load(tmp_path / name / "model.pt", weights_only=True)
        return ck
    a, b, c = weights("a", None), weights("b", "3"), weights("c", "4")
    assert a["config"]["seed"] == 3 and c["config"]["seed"] == 4
    assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
    assert any(not torch.equal(a["model"][k], c["model"][k]) for k in a["model"] if a["model"][k].is_floating_point())


def test_outputs_follow_the_command_line_and_never_touch_tracked_reports(tmp_path, monkeypatch):
    """`lada pretrain --out X --metrics Y` writes its curve beside Y, `--curves Z` at Z, `lada finetune
    --out X` everything inside X: nothing under the working directory's reports/ (DVC's tracked files)."""
    import yaml

    from pipeline.stages import train as stage
    from train_fixtures import write_frames
    write_frames(tmp_path / "frames", episodes=4, steps=4)
    run = dict(batch_size=4, steps=1, eval_every=100, eval_batches=1, checkpoint_every=100, heldout_fraction=0.3,
               optim={"warmup_steps": 1})
    src = {"fixture": str(tmp_path / "frames")}
    params = {"model": {"chunk": 2}, "primitives": {}, "pretrain": dict(run, sources=src, shuffle_buffer=8),
              "finetune": dict(run, benchmarks={"fix": {"sources": src}}, augment={"enabled": False})}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.delenv("LADA_CURVES_DIR", raising=False)
    kw = dict(params=tmp_path / "params.yaml", resume=False, log_every=100)
    stage.pretrain(variant="lada", out=tmp_path / "pre", metrics=tmp_path / "m" / "pre.json", curves=None, **kw)
    assert (tmp_path / "m" / "pre.json").is_file()
    assert (tmp_path / "m" / "pre.csv").read_text().startswith("step,")
    stage.pretrain(variant="lada", out=tmp_path / "pre2", metrics=tmp_path / "m" / "pre2.json",
                   curves=tmp_path / "c" / "pre2.csv", **kw)
    assert (tmp_path / "c" / "pre2.csv").is_file() and not (tmp_path / "m" / "pre2.csv").exists()
    stage.finetune(variant="scratch", benchmark="fix", pretrained=None, out=tmp_path / "ft", metrics=None,
                   curves=None, **kw)
    assert (tmp_path / "ft" / "metrics.json").is_file() and (tmp_path / "ft" / "curve.csv").is_file()
    assert list(work.iterdir()) == [], [str(p) for p in work.rglob("*")]


@pytest.mark.parametrize("text, words", [
    ("pretrain: [unclosed\n", ["not valid YAML"]),
    ("pretrain: {steps: forty}\n", ["pretrain.steps: expected an integer, found 'forty'"]),
    ("pretrain: {stepz: 3}\n", ["pretrain", "unknown", "'stepz'"]),
    ("pretrain: {steps: -4}\n", ["pretrain.steps: expected a positive integer, found -4"]),
    ("pretrain: {optim: {lr: .nan}}\n", ["pretrain.optim.lr: expected a finite number, found nan"]),
    ("pretrain: {variants: {lada: {batch_size: 2.5}}}\n", ["pretrain.variants.lada.batch_size: expected an integer"]),
    ("finetune: {benchmarks: {fix: {steps: -5}}}\n", ["finetune.benchmarks.fix.steps: expected a positive integer, found -5"]),
])
def test_params_errors_are_one_line_naming_file_and_key(tmp_path, text, words):
    from typer.testing import CliRunner

    from pipeline.cli import app
    p = tmp_path / "params.yaml"
    p.write_text(text)
    cmd = ["finetune", "--variant", "scratch", "--benchmark", "fix"] if text.startswith("finetune") else ["pretrain"]
    r = CliRunner().invoke(app, [*cmd, "--params", str(p), "--out", str(tmp_path / "o")])
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code == 2 and len(lines) == 1, (r.exit_code, r.output, r.exception)
    for w in [str(p), *words]:
        assert w in lines[0], (w, lines[0])
    assert not (tmp_path / "o").exists()


def test_an_empty_heldout_split_fails_before_training(tmp_path):
    from train_fixtures import write_frames
    write_frames(tmp_path / "frames", episodes=3, steps=4)
    cfg = FinetuneConfig(sources={"fixture": str(tmp_path / "frames")}, heldout_fraction=0.0, model={"chunk": 2},
                         augment={"enabled": False}, **{**TINY, "steps": 1})
    with pytest.raises(ValueError, match="held-out split of sources \\['fixture'\\] is empty"):
        finetune(cfg, tmp_path / "ft")
    assert not (tmp_path / "ft").exists()


def test_soft_contrastive_paths_learn_where_the_primitives_are_visible(tmp_path):
    """The fixture draws each frame's translation and gripper into the image, so the primitives of
    unseen frames can be read off: 60 LaDA steps (default τ 0.07 and S weights) bring the held-out
    excess of both soft paths below half the uniform prediction's and retrieval above 2x its
    majority baseline (measured 0.245 / 0.266 of uniform, retrieval 0.64 vs 0.19; after 30 steps
    still 0.99 / 1.40). The held-out numbers reconcile: excess = loss − entropy, uniform = ln 16 − entropy."""
    cfg = PretrainConfig(steps=60, batch_size=16, eval_every=1000, eval_batches=4, checkpoint_every=1000,
                         augment={"enabled": False}, optim={"warmup_steps": 5, "lr": 1e-3})
    m = pretrain(cfg, tmp_path, train_data=PretrainItems(128), heldout_data=PretrainItems(64, seed=1))
    h = m["heldout"]
    for name in ("L_a", "L_m"):
        c = h["contrastive"][name]
        assert c["excess"] == pytest.approx(c["loss"] - c["entropy"])
        assert c["uniform"] == pytest.approx(math.log(16) - c["entropy"])
        assert 0 <= c["excess_ratio"] < 0.5, (name, c)
    assert h["retrieval_accuracy"] >= 2 * h["retrieval_majority"]
    assert h["retrieval_majority"] < h["retrieval_heads_reference"] <= 1
    # the heads read the drawn primitives too: the similarity they imply learns part of the excess
    ref = h["contrastive"]["heads_reference"]
    assert ref["entropy"] == pytest.approx(h["contrastive"]["L_a"]["entropy"])
    assert 0 <= ref["excess"] and ref["excess_ratio"] < 1.0, ref
    t = m["train"]
    assert t["excess_uniform"] == pytest.approx(math.log(16) - t["H_S"])
    assert t["L_a_excess"] == pytest.approx(t["L_a"] - t["H_S"])


def test_resume_auto_continues_only_an_unfinished_run_of_the_same_inputs(tmp_path, capsys):
    """dvc.yaml's training stages run with --resume-auto over persisted outputs: an interrupted run
    continues (same weights as uninterrupted), anything else starts over and says why."""
    import shutil

    from lada.train import checkpoint as C
    cfg = FinetuneConfig(model={"chunk": 4}, steps=4, keep_periodic=True, **dict(TINY, checkpoint_every=2))
    data = dict(train_data=FinetuneItems(16, chunk=4), heldout_data=FinetuneItems(8, chunk=4, seed=1))
    inputs = {"lada_sources": "x", "data/a": "1"}
    finetune(cfg, tmp_path / "plain", inputs=inputs, **data)
    plain = C.load(tmp_path / "plain" / "model.pt")
    assert plain["inputs"] == inputs                                     # the model names what it was trained from

    def interrupted(name):                        # a run killed after step 2's checkpoint
        d = tmp_path / name / "checkpoints"
        d.mkdir(parents=True)
        shutil.copy(tmp_path / "plain" / "checkpoints" / "step_0000002.pt", d / "last.pt")
        return tmp_path / name

    def weights_equal(a, b):
        return all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])

    capsys.readouterr()
    rows = []
    finetune(cfg, interrupted("same"), resume="auto", inputs=inputs, log_fn=lambda m, s: rows.append(s), **data)
    assert "resuming at step 2 of 4" in capsys.readouterr().out
    assert weights_equal(C.load(tmp_path / "same" / "model.pt"), plain)
    assert rows[:2] == [1, 2] and rows[2:] == [3, 4, 4]                # steps 1-2 replayed from the checkpoint

    changed = dict(inputs, **{"data/a": "2"})
    finetune(cfg, interrupted("data"), resume="auto", inputs=changed, **data)
    assert "starting over, not resuming: its inputs changed since (data/a)" in capsys.readouterr().out

    other = FinetuneConfig(model={"chunk": 4}, steps=4, keep_periodic=True,
                           **dict(TINY, checkpoint_every=2, optim={"warmup_steps": 1, "lr": 1e-2}))
    finetune(other, interrupted("config"), resume="auto", inputs=inputs, **data)
    assert "differing keys: optim.lr" in capsys.readouterr().out

    finetune(cfg, tmp_path / "plain", resume="auto", inputs=inputs, **data)   # dvc repro -f of a finished run
    assert "starting over, not resuming: it is a finished run (step 4 of 4)" in capsys.readouterr().out

    torn = interrupted("torn")
    (torn / "checkpoints" / "last.pt").write_bytes(b"\x80\x02 torn")
    finetune(cfg, torn, resume="auto", inputs=inputs, **data)
    assert "starting over, not resuming: unreadable" in capsys.readouterr().out
    assert weights_equal(C.load(torn / "model.pt"), plain)             # from step 0: the same run again

    with pytest.raises(ValueError, match="resume must be"):
        finetune(cfg, tmp_path / "bad", resume="yes", inputs=inputs, **data)


def test_inputs_fingerprint_follows_the_bytes_of_data_and_initial_weights(tmp_path):
    from lada.train import checkpoint as C
    src = tmp_path / "frames"
    src.mkdir()
    (src / "part-0.parquet").write_bytes(b"abc")
    init = tmp_path / "init.pt"
    init.write_bytes(b"weights")
    a = C.inputs_fingerprint({"d": src}, init)
    assert set(a) == {"lada_sources", "data/d", "pretrained"}
    assert C.inputs_fingerprint({"d": src}, init) == a
    (src / "part-0.parquet").write_bytes(b"abd")
    assert C.inputs_fingerprint({"d": src}, init)["data/d"] != a["data/d"]
    init.write_bytes(b"weight2")
    assert C.inputs_fingerprint({"d": src}, init)["pretrained"] != a["pretrained"]
    with pytest.raises(FileNotFoundError, match="data source 'e'"):
        C.inputs_fingerprint({"e": tmp_path / "missing"})


def test_training_stages_resume_an_interrupted_dvc_repro():
    """DVC deletes a stage's outputs before running it unless they persist: every training stage
    keeps its run folder and continues it with --resume-auto (tested above), in dvc repro and in the
    Prefect flow alike (pipeline.flows clears only non-persistent outs)."""
    import yaml

    from pipeline.dvcfile import load_stages
    root = Path(__file__).resolve().parents[1]
    stages = load_stages(root / "dvc.yaml", yaml.safe_load((root / "params.yaml").read_text()))
    training = {n: s for n, s in stages.items() if s.cmds[0].startswith(("lada pretrain", "lada finetune"))}
    params = yaml.safe_load((root / "params.yaml").read_text())
    assert len([n for n in training if n.startswith("pretrain@")]) == len(params["runs"]) == 12   # 4 variants x 3 seeds
    assert len(training) >= 12 + 7 + 2
    for name, st in training.items():
        assert "--resume-auto" in st.cmds[0].split(), name
        runs = [o for o in st.outs if o.path.startswith("models/")]
        assert runs and all(o.persist for o in runs), name


def test_every_profile_names_its_t_sne_datasets_among_its_pretraining_sources():
    """The embeddings stage reads its frames from params (embeddings.datasets -> pretrain.sources),
    so a profile without libero_90/Coffee_D0 (paper: OXE; smoke: four datasets) still runs it."""
    from pipeline.params import load_params, load_profile
    root = Path(__file__).resolve().parents[1]
    for f, p in [("params.yaml", load_params(root / "params.yaml")),
                 *((f"params/{n}.yaml", load_profile(n, root)) for n in ("paper", "smoke"))]:
        names = p["embeddings"]["datasets"]
        assert names and set(names) <= set(p["pretrain"]["sources"]), f
    assert "--frames" not in (root / "dvc.yaml").read_text().split("embeddings:", 1)[1].split("deps:", 1)[0]


def test_heads_retrieval_is_the_description_of_the_jointly_likeliest_classes():
    import torch
    from lada.train.pretraining import _heads_retrieval
    y = {"translation": torch.tensor([0, 1, 1, 2]), "rotation": torch.tensor([0, 0, 0, 1]),
         "gripper": torch.tensor([1, 0, 0, 1])}
    own = torch.tensor([0, 1, 1, 2])                              # frames 1 and 2 share a description
    sure = {n: torch.nn.functional.one_hot(v, 4).float() * 50 for n, v in y.items()}
    assert _heads_retrieval(sure, y, own).tolist() == [0, 1, 1, 2]
    # frame 0's translation head says 2 (logit 60) and its other heads (0, 1) at logit 50: its own
    # description (0, 0, 1) misses translation by 60 nats, description 2 = (2, 1, 1) misses
    # rotation by 50, description 1 = (1, 0, 0) misses two heads: the joint score picks 2
    wrong = {n: v.clone() for n, v in sure.items()}
    wrong["translation"][0] = torch.tensor([0.0, 0.0, 60.0, 0.0])
    assert _heads_retrieval(wrong, y, own).tolist() == [2, 1, 1, 2]
    flat = {n: torch.zeros(4, 4) for n in y}                      # no knowledge: every score ties
    assert _heads_retrieval(flat, y, own).tolist() == [0, 0, 0, 0]
