import numpy as np
import pytest
import torch

from lada.baselines import clip_rt as C


def _actions(n: int = 600, seed: int = 0) -> np.ndarray:
    """Canonical actions shaped like a 20 Hz OSC expert's: a few mm/deg a step, some exact zeros
    (an axis at rest), a gripper that closes for the middle third."""
    rng = np.random.default_rng(seed)
    a = rng.normal(scale=[0.008, 0.008, 0.01, 0.03, 0.03, 0.06, 0.0], size=(n, 7))
    a[:, :6][rng.random((n, 6)) < 0.2] = 0.0
    a[:, 6] = (np.arange(n) % 90 >= 30) & (np.arange(n) % 90 < 60)
    return a


def test_number_words_and_phrases_in_clip_rt_style():
    assert C.number_words("2") == "two" and C.number_words("1.25") == "one point two five"
    assert C.number_words("47") == "forty-seven" and C.number_words("120") == "one hundred twenty"
    v = C.Vocabulary(((-0.02, 0.0, 0.01, 0.015), (0.0,), (0.0,), (0.0,), (0.0, np.radians(5)), (0.0,)))
    ph = v.phrases
    assert ph[:4] == ["move the arm backward by two centimeters", "do not move the arm forward or backward",
                      "move the arm forward by one centimeter", "move the arm forward by one point five centimeters"]
    assert "pitch the arm counterclockwise by five degrees" in ph and "do not yaw the arm" in ph
    assert ph[-2:] == ["open the gripper", "close the gripper"] and len(ph) == v.size == 4 + 1 + 1 + 1 + 2 + 1 + 2
    assert v.sizes == (4, 1, 1, 1, 2, 1, 2) and (v.open_id, v.close_id) == (10, 11)
    with pytest.raises(ValueError, match="include 0"):
        C.Vocabulary(((0.01,), (0.0,), (0.0,), (0.0,), (0.0,), (0.0,)))


def test_fit_is_deterministic_per_sign_kmeans_with_a_zero_phrase():
    a = _actions()
    v = C.fit_vocabulary(a)
    assert v == C.fit_vocabulary(a[np.random.default_rng(1).permutation(len(a))])      # row order does not matter
    assert v.sizes == (7,) * 6 + (2,) and len(set(v.phrases)) == v.size
    for axis, vals in enumerate(v.values):
        vals = np.asarray(vals)
        assert (vals < 0).sum() == (vals > 0).sum() == C.MAGNITUDES_PER_SIGN and 0.0 in vals
        x = a[:, axis]
        # the centroids are the k-means fixed point: each is the mean of the values nearest it
        pos = x[x > C.NOOP_NORM * C.OSC_SCALE[axis]]
        c = vals[vals > 0]
        near = np.abs(pos[:, None] - c[None]).argmin(1)
        np.testing.assert_allclose([pos[near == j].mean() for j in range(len(c))], c, rtol=1e-9)
    # an axis with no motion of one sign gets no phrases of that sign; a 1-frame fit still works
    one = C.fit_vocabulary(np.array([[0.01, 0, 0, 0, 0, -0.1, 1.0]]))
    assert one.values[0] == (0.0, 0.01) and one.values[5] == (-0.1, 0.0) and one.values[1] == (0.0,)


def test_encode_decode_round_trip():
    """encode -> decode maps each axis to its nearest vocabulary value and keeps the gripper
    command exactly; decoding the encoding of a decoded action is the identity."""
    a = _actions(seed=2)
    v = C.fit_vocabulary(_actions())
    ids = v.encode(a)
    assert ids.shape == (len(a), 7) and (v.group_of()[ids] == np.arange(7)).all()
    d = v.decode(ids)
    for axis, vals in enumerate(v.values):
        vals = np.asarray(vals)
        nearest = vals[np.abs(a[:, axis, None] - vals[None]).argmin(1)]
        np.testing.assert_allclose(d[:, axis], nearest, atol=1e-7)
        # the quantisation error is at most half the widest gap between neighbouring values
        inside = (a[:, axis] >= vals[0]) & (a[:, axis] <= vals[-1])
        assert np.abs(d[inside, axis] - a[inside, axis]).max() <= np.diff(vals).max() / 2 + 1e-7
    np.testing.assert_array_equal(d[:, 6], a[:, 6])                      # absolute open/close, every frame
    np.testing.assert_array_equal(v.encode(d), ids)
    np.testing.assert_allclose(v.decode(v.encode(d)), d)
    assert (ids[:, 6] == v.close_id).sum() == (a[:, 6] > 0.5).sum() > 0
    with pytest.raises(ValueError, match="its own group"):
        v.decode(ids[:, ::-1])
    assert C.Vocabulary.from_dict(v.to_dict()) == v and v.from_dict(v.to_dict()).phrases == v.phrases


def test_noop_is_ofts_test():
    a = np.zeros((4, 7))
    a[1, 0] = 0.01                         # arm motion
    a[2, 6] = 1.0                          # gripper changes
    a[3, 3] = 1e-6                         # far below 1e-4 of 0.5 rad
    prev = np.array([0.0, 0.0, 0.0, 0.0])
    assert C.is_noop(a, prev).tolist() == [True, False, False, True]
    assert C.is_noop(a[2:3], np.array([1.0])).tolist() == [True]         # closed and stays closed


def test_best_is_per_group_argmax_and_loss_is_multi_positive_bce():
    v = C.fit_vocabulary(_actions())
    scores = torch.full((2, v.size), -1.0)
    want = np.array([[sl.start + (k % (sl.stop - sl.start)) for k, sl in enumerate(v.ids)],
                     [sl.stop - 1 for sl in v.ids]])
    for r in range(2):
        scores[r, want[r]] = 1.0
    scores[0, v.ids[0].stop - 1] = 0.5                                  # a runner-up in group x
    np.testing.assert_array_equal(v.best(scores), want)
    a = v.decode(want)
    assert a[1, 6] == 1.0 and a[0, 6] == 0.0                            # close, open
    torch.manual_seed(0)
    ctx, keys = torch.randn(3, 8), torch.randn(v.size, 8)
    labels = torch.from_numpy(v.encode(_actions(3, seed=4)))
    obj = C.ClipRtObjective()
    loss = obj(ctx, keys, labels)
    logits = obj.logit_scale.exp() * (torch.nn.functional.normalize(ctx, dim=-1)
                                      @ torch.nn.functional.normalize(keys, dim=-1).T) + obj.logit_bias
    t = torch.zeros(3, v.size)
    for r in range(3):
        t[r, labels[r]] = 1.0
    assert t.sum(1).tolist() == [7.0, 7.0, 7.0]                         # one positive per group
    assert loss.item() == pytest.approx(torch.nn.functional.binary_cross_entropy_with_logits(logits, t).item())
    keep = torch.tensor([True, False, True])
    kept = obj(ctx, keys, labels, keep)
    assert kept.item() == pytest.approx(torch.nn.functional.binary_cross_entropy_with_logits(
        logits[keep], t[keep]).item())
    assert obj(ctx, keys, labels, torch.zeros(3, dtype=torch.bool)).item() == 0.0       # all no-ops: no NaN
    loss.backward()
    assert obj.logit_scale.grad is not None and obj.logit_bias.grad is not None
    np.testing.assert_array_equal(obj.predict(ctx, keys, v), v.best(torch.nn.functional.normalize(ctx, dim=-1)
                                                                    @ torch.nn.functional.normalize(keys, dim=-1).T))


def test_group_tally_counts_a_policy_that_never_grasps():
    """A prediction right on every arm group but always "open": gripper accuracy is the open
    share, close recall 0, and the closing events are all missed -- no previous state helps it."""
    from lada.train.clip_rt_vocab import GroupTally
    a = _actions(180)
    v = C.fit_vocabulary(a)
    true = v.encode(a)
    prev = np.concatenate([[0.0], a[:-1, 6]])
    pred = true.copy()
    pred[:, 6] = v.open_id
    tally = GroupTally(v)
    keep = np.ones(len(a), dtype=bool)
    keep[5] = False
    tally.add(pred, true, prev, keep)
    s = tally.summary()
    closed = a[keep, 6] > 0.5
    assert s["frames"] == 179 and s["group_accuracy"]["x"] == 1.0
    assert s["gripper_accuracy"] == pytest.approx(1 - closed.mean())
    assert s["gripper_recall"] == {"close": 0.0, "open": 1.0}
    assert s["gripper_events"]["closing"] == 2 and s["gripper_event_recall"]["closing"] == 0.0
    assert s["gripper_event_recall"]["opening"] == 1.0 and s["action_accuracy"] == pytest.approx(1 - closed.mean())
    assert s["group_majority"]["gripper"] == pytest.approx(max(closed.mean(), 1 - closed.mean()))


def test_clip_rt_encodes_its_published_prompt_not_the_bare_instruction(monkeypatch):
    """CLIP-RT's text query wraps the instruction in its motion question (clip-rt/clip-rt's README
    and LIBERO scripts); fine-tuning, pretraining and the policy all encode that string."""
    assert C.PROMPT == "what motion should the robot arm perform to complete the instruction '{}'?"
    assert C.prompted(["open the drawer"]) == [
        "what motion should the robot arm perform to complete the instruction 'open the drawer'?"]
    from lada.model import LadaModel, ModelConfig
    from lada.train.objectives import FinetuneObjective
    torch.manual_seed(0)
    model = LadaModel(ModelConfig(chunk=4))
    seen: list[list[str]] = []
    real = model.tokenize
    monkeypatch.setattr(model, "tokenize", lambda texts: (seen.append(list(texts)), real(texts))[1])
    images = torch.zeros(2, 32, 32, 3, dtype=torch.uint8)
    with torch.no_grad():
        FinetuneObjective(model, "clip_rt").embed(images, ["pick up the bowl", "open the drawer"])
    assert seen[-1] == C.prompted(["pick up the bowl", "open the drawer"])
    seen.clear()                       # LaDA keeps the bare instruction (the paper's L_t)
    with torch.no_grad():
        FinetuneObjective(model, "l1").embed(images, ["pick up the bowl"])
    assert seen[-1] == ["pick up the bowl"]


def test_training_vocabulary_is_fitted_to_the_training_split_the_dataset_reads(tmp_path):
    """From the frames directories: the training split's frames that the dataset's own filter
    keeps (here one instruction of three), no-ops dropped -- the same vocabulary as fitting the
    actions of the items the dataset yields."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent))
    from train_fixtures import INSTRUCTIONS, write_frames

    from lada.data.frames import FinetuneDataset
    from lada.train.clip_rt_vocab import fit_training_vocabulary
    write_frames(tmp_path / "f", episodes=12, steps=6, size=32)
    sources = {"a": str(tmp_path / "f")}
    ds = FinetuneDataset(sources, image_size=32, chunk=2, heldout_fraction=0.25, instructions=INSTRUCTIONS[:1])
    items = list(ds)
    acts = np.stack([it["actions"][0].numpy() for it in items])
    prev = np.array([float(it["prev_gripper"]) for it in items])
    got = fit_training_vocabulary(ds, sources, 0.25)
    assert got == C.fit_vocabulary(acts[~C.is_noop(acts, prev)])
    everything = FinetuneDataset(sources, image_size=32, chunk=2, heldout_fraction=0.25)
    assert len(list(everything)) > len(items) and fit_training_vocabulary(everything, sources, 0.25) != got
