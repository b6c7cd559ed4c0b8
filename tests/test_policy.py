"""Policies rebuilt from a checkpoint act exactly like the model that wrote it."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from train_fixtures import FinetuneItems, record_finetune_objectives  # noqa: E402

from lada.actions import canonical_to_osc  # noqa: E402
from lada.policy import ClipRtPolicy, LadaPolicy, load_policy  # noqa: E402
from lada.sim.base import Policy  # noqa: E402
from lada.train import FinetuneConfig, finetune  # noqa: E402

torch.set_num_threads(1)
TINY = dict(batch_size=8, steps=2, eval_every=100, eval_batches=1, checkpoint_every=100, optim={"warmup_steps": 1})


def _train(tmp_path, monkeypatch, objective):
    made = record_finetune_objectives(monkeypatch)
    finetune(FinetuneConfig(objective=objective, model={"chunk": 4}, **TINY), tmp_path,
             train_data=FinetuneItems(16, chunk=4), heldout_data=FinetuneItems(8, chunk=4, seed=1))
    return made[0]


def test_lada_policy_from_checkpoint_reproduces_the_writer(tmp_path, monkeypatch):
    writer = _train(tmp_path, monkeypatch, "l1").eval()
    ck = torch.load(tmp_path / "model.pt", weights_only=True)
    from lada.train.augment import center_crop
    from lada.train.normalize import ActionNormalizer
    norm = ActionNormalizer(ck["action_stats"], ck["normalization"])
    image = np.random.default_rng(0).integers(0, 256, (80, 80, 3), dtype=np.uint8)
    with torch.no_grad():
        x = center_crop(torch.from_numpy(image)[None], 0.9)
        m = writer.model
        y = m.predict_actions(m.action_embedding(m.preprocess(x), m.tokenize(["open the drawer"])))[0].numpy()
    expected = canonical_to_osc(norm.unnormalize(y))
    for path in (tmp_path / "model.pt", tmp_path / "checkpoints" / "last.pt"):
        policy = LadaPolicy.from_checkpoint(path)
        assert isinstance(policy, Policy)
        got = policy.predict(image, "open the drawer")
        assert got.shape == (4, 7) and got.dtype == np.float32
        np.testing.assert_array_equal(got, expected)
        assert set(np.unique(got[:, 6])) <= {-1.0, 1.0}                  # gripper binarised
        assert np.abs(got).max() <= 1.0                                  # OSC_POSE range
    canon = LadaPolicy.from_checkpoint(tmp_path / "model.pt", action_space="canonical").predict(image, "open the drawer")
    assert set(np.unique(canon[:, 6])) <= {0.0, 1.0}
    with pytest.raises(ValueError, match="uint8"):
        policy.predict(image.astype(np.float32), "open the drawer")


def test_clip_rt_policy_from_checkpoint_reproduces_the_writer(tmp_path, monkeypatch):
    writer = _train(tmp_path, monkeypatch, "clip_rt").eval()
    from lada.baselines.clip_rt import Vocabulary
    vocab = writer.vocabulary
    assert vocab is not None and Vocabulary.from_dict(torch.load(tmp_path / "model.pt", weights_only=True)[
        "clip_rt_vocabulary"]) == vocab
    image = np.random.default_rng(1).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    from lada.train.augment import center_crop
    with torch.no_grad():
        x = center_crop(torch.from_numpy(image)[None], 0.9)
        ctx = writer.embed(x, ["pick up the red block"])
        cls = writer.clip_rt.predict(ctx, writer.model.encode_descriptions(vocab.phrases, trim=True), vocab)
    expected = canonical_to_osc(vocab.decode(cls))
    policy = load_policy(tmp_path / "model.pt")
    assert isinstance(policy, ClipRtPolicy) and isinstance(policy, Policy) and policy.vocabulary == vocab
    got = policy.predict(image, "pick up the red block")
    np.testing.assert_allclose(got, expected, atol=1e-6)
    assert got.shape == (1, 7)
    # the gripper is decided every step: a second query of the same frame answers the same
    np.testing.assert_array_equal(policy.predict(image, "pick up the red block"), got)
    # a checkpoint without the vocabulary (the 50-class CLIP-RT*'s) is refused, naming why
    ck = torch.load(tmp_path / "model.pt", weights_only=True)
    ck.pop("clip_rt_vocabulary")
    torch.save(ck, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="clip_rt_vocabulary"):
        ClipRtPolicy.from_checkpoint(tmp_path / "old.pt")
    with pytest.raises(ValueError, match="L1 fine-tuning checkpoint"):
        LadaPolicy.from_checkpoint(tmp_path / "model.pt")
