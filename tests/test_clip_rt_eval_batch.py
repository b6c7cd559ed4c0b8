"""CLIP-RT*'s cheaper closed-loop evaluation: the instruction feature is cached (queries stay
bit-identical), and the E lockstep envs of an evaluator worker get forks of one ClipRtPolicy whose
queries are answered by one image-tower forward, each row with its own fork's gripper.

No simulator: a tiny random model, and for the evaluator path a fake env."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from lada.actions import canonical_to_osc
from lada.baselines.clip_rt import CLOSE, OPEN, context, decode, prompted
from lada.policy import ClipRtPolicy
from lada.sim import pool
from lada.sim.base import EvalProtocol, TaskSpec
from lada.train.augment import center_crop

torch.set_num_threads(1)
S = 64                                   # image side
CROP = 0.9
FORWARD_5CM, BACKWARD_5CM = 5, 2         # class ids: x axis, bins of -20 -10 -5 -1 1 5 10 20 cm


@pytest.fixture(scope="module")
def model():
    from lada.model import LadaModel, ModelConfig
    torch.manual_seed(0)
    return LadaModel(ModelConfig(chunk=4)).eval()


def _image(f: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.broadcast_to(f[..., None], (S, S, 3)).astype(np.uint8))


_yy, _xx = np.mgrid[:S, :S]
REFS = [_image(np.zeros((S, S))), _image(np.full((S, S), 255)), _image(((_xx // 8 + _yy // 8) % 2) * 255),
        np.random.default_rng(0).integers(0, 256, (S, S, 3), dtype=np.uint8)]
REF_CLASSES = [FORWARD_5CM, CLOSE, OPEN, BACKWARD_5CM]
INSTRUCTIONS = ["open the top drawer", "pick up the bowl", "put the cup on the plate"]


def _keyed_class_text(policy: ClipRtPolicy, instructions: list[str]) -> torch.Tensor:
    """(50, E) class texts under which ``REFS[j]`` decodes to ``REF_CLASSES[j]`` whatever the
    instruction: a random tiny model's image features barely move between images (cos > 0.99) and
    its own class texts pick a class by instruction only, so a test could not tell images apart.
    Row ``REF_CLASSES[j]`` is image j's feature with the mean image feature and the instructions'
    text features projected out (then, by Cauchy-Schwarz, image j scores highest on its own row);
    the other rows are zero."""
    m = policy.model
    with torch.no_grad():
        v = F.normalize(m.encode_image(m.preprocess(center_crop(torch.from_numpy(np.stack(REFS)), CROP))).float(), dim=-1)
        text = F.normalize(torch.cat([policy._text(s) for s in instructions]).float(), dim=-1)
    q = torch.linalg.qr(torch.cat([v.mean(0, keepdim=True), text]).T).Q                 # (E, 1 + n)
    rows = torch.zeros(50, v.shape[1])
    rows[REF_CLASSES] = F.normalize(v - (v @ q) @ q.T, dim=-1)
    return rows


def _keyed_policy(model, repeat: int = 1) -> ClipRtPolicy:
    p = ClipRtPolicy(model, CROP, repeat=repeat)
    p.class_text = _keyed_class_text(p, INSTRUCTIONS)
    for ref, cls in zip(REFS, REF_CLASSES):                 # the keying holds, or the tests mean nothing
        assert [int(c) for c in p._classes(torch.from_numpy(ref)[None], INSTRUCTIONS[:1])] == [cls]
    return p


def _uncached_predict(p: ClipRtPolicy, image: np.ndarray, instruction: str) -> np.ndarray:
    """``ClipRtPolicy.predict`` as it was before the cache: the text tower on every query."""
    m = p.model
    with torch.no_grad():
        x = center_crop(torch.from_numpy(image)[None], p.crop_scale)
        text = m.encode_text(m.tokenize(prompted([instruction])), trim=True)
        ctx = context(m.encode_image(m.preprocess(x)), text).float()
        cls = (F.normalize(ctx, dim=-1) @ p.class_text.T).argmax(1).numpy()
    a = decode(cls, np.array([p.gripper]))
    p.gripper = float(a[0, 6])
    return canonical_to_osc(np.repeat(a, p.repeat, axis=0))


# ---- the instruction cache ---------------------------------------------------------------------

def test_cached_predict_is_bit_identical_to_the_uncached_one(model, monkeypatch):
    """Two instructions, asked in turns over several steps: every answer and every gripper equals
    the uncached computation's exactly, the cached feature is the tensor a fresh batch-of-one call
    computes, and the text tower runs once per instruction."""
    cached, fresh = ClipRtPolicy(model, CROP), ClipRtPolicy(model, CROP)
    calls = []
    real = model.encode_text
    monkeypatch.setattr(model, "encode_text", lambda tokens, trim=False: (calls.append(len(tokens)),
                                                                          real(tokens, trim=trim))[1])
    rng = np.random.default_rng(3)
    for step in range(6):
        image = rng.integers(0, 256, (S, S, 3), dtype=np.uint8)
        s = INSTRUCTIONS[step % 2]
        got = cached.predict(image, s)
        assert np.array_equal(got, _uncached_predict(fresh, image, s)) and got.dtype == np.float32
        assert cached.gripper == fresh.gripper
    assert sorted(cached.text_cache) == sorted(INSTRUCTIONS[:2])
    assert len(calls) == 2 + 6                             # cached: once per instruction; fresh: every step
    with torch.no_grad():
        for s in INSTRUCTIONS[:2]:
            assert torch.equal(cached.text_cache[s], real(model.tokenize(prompted([s])), trim=True))


def test_text_cache_is_bounded_and_stays_shared_with_forks(model):
    p = ClipRtPolicy(model, CROP)
    p.TEXT_CACHE_SIZE = 2
    f = p.fork()
    image = REFS[3]
    for s in INSTRUCTIONS:
        f.predict(image, s)
    assert f.text_cache is p.text_cache and len(p.text_cache) <= 2 and INSTRUCTIONS[-1] in p.text_cache


# ---- forks and their group prediction ----------------------------------------------------------

def test_forks_share_the_model_and_keep_their_own_gripper(model):
    p = ClipRtPolicy(model, CROP)
    p.gripper = 1.0
    f = p.fork()
    assert f is not p and f.model is p.model and f.class_text is p.class_text and f.text_cache is p.text_cache
    assert f.family is p.family and f.gripper == 0.0 and p.gripper == 1.0      # a fork starts reset
    g = f.fork()
    f.gripper = g.gripper = 1.0
    f.reset()
    assert f.gripper == 0.0 and g.gripper == 1.0 and p.gripper == 1.0          # reset is per fork
    assert ClipRtPolicy(model, CROP).family is not p.family


@pytest.mark.parametrize("keyed_by", ["image", "instruction"])
def test_predict_siblings_rows_are_each_forks_own_predict(model, keyed_by):
    """3 forks, different images, instructions and grippers, one image-tower forward: each row has
    the class and the actions its fork's own ``predict`` gives, and each fork's gripper moves as
    its own ``predict`` would move it. ``image``: class texts keyed to the images (close from
    open, then a forward and a backward motion, each keeping its own closed gripper); ``instruction``: the
    policy's own class texts, which a random model answers by instruction."""
    p = _keyed_policy(model, repeat=2) if keyed_by == "image" else ClipRtPolicy(model, CROP, repeat=2)
    forks = [p.fork() for _ in range(3)]
    for f, g in zip(forks, (0.0, 1.0, 1.0)):
        f.gripper = g
    images = np.stack([REFS[1], REFS[0], REFS[3]])
    instructions = INSTRUCTIONS[:3]
    refs = []
    for f in forks:                                    # a twin with the same gripper answers alone
        twin = f.fork()
        twin.gripper = f.gripper
        refs.append(twin)
    expected = [r.predict(images[i], instructions[i]) for i, r in enumerate(refs)]
    batch = p.predict_siblings(forks, images, instructions)
    assert batch.shape == (3, 2, 7) and batch.dtype == np.float32
    with torch.no_grad():
        batch_cls = p._classes(torch.from_numpy(images), instructions)
        alone_cls = [int(p._classes(torch.from_numpy(images[i])[None], [instructions[i]])[0]) for i in range(3)]
    assert batch_cls.tolist() == alone_cls
    if keyed_by == "image":
        assert alone_cls == [CLOSE, FORWARD_5CM, BACKWARD_5CM]
    else:
        assert len(set(alone_cls)) > 1                 # the instructions do lead to different motions
    for i in range(3):
        np.testing.assert_allclose(batch[i], expected[i], atol=1e-6)
        assert forks[i].gripper == refs[i].gripper
    if keyed_by == "image":
        assert [f.gripper for f in forks] == [1.0, 1.0, 1.0]
        assert batch[:, 0, 6].tolist() == [1.0, 1.0, 1.0]                  # OSC gripper: +1 closed
        assert batch[1, 0, 0] > 0 > batch[2, 0, 0]                          # forward, backward
    assert p.gripper == 0.0                            # not among the siblings asked: untouched


def test_predict_siblings_refuses_strangers_and_repeats_and_changes_nothing_when_it_raises(model):
    p = ClipRtPolicy(model, CROP)
    f, stranger = p.fork(), ClipRtPolicy(model, CROP)
    f.gripper = p.gripper = 1.0
    images = np.stack(REFS[:2])
    for siblings, match in (([p, stranger], "forks"), ([f, f], "twice"), ([p], "siblings for")):
        with pytest.raises(ValueError, match=match):
            p.predict_siblings(siblings, images, INSTRUCTIONS[:2])
    with pytest.raises(ValueError, match="uint8"):
        p.predict_siblings([p, f], images.astype(np.float32), INSTRUCTIONS[:2])
    assert p.gripper == f.gripper == 1.0


# ---- the evaluator: _Policies forks, Runner._answer groups siblings ----------------------------

PROTO = EvalProtocol(max_steps=40, num_wait_steps=1, image_size=S, action_chunk=8)
TASKS = [TaskSpec("fake_clip_rt", t, f"task{t}", INSTRUCTIONS[t], 3, PROTO) for t in range(2)]


class _CountingFactory:
    def __init__(self, model):
        self.model, self.built = model, 0

    def __call__(self) -> ClipRtPolicy:
        self.built += 1
        return _keyed_policy(self.model)


def test_policies_give_slots_after_the_first_forks_of_its_instance(model):
    factory = _CountingFactory(model)
    policies = pool._Policies({"clip": factory})
    got = [policies.get("clip", s)[0] for s in (0, 1, 2, 1, 0)]
    assert factory.built == 1 and got[3] is got[1] and got[4] is got[0]
    assert len({id(p) for p in got[:3]}) == 3 and all(p.family is got[0].family for p in got)


def _slot(k: int, policy: ClipRtPolicy, image: np.ndarray, task: TaskSpec) -> pool._Slot:
    slot = pool._Slot(k, ("clip", task, 0, PROTO, False, ""), policy)
    slot.image = image
    return slot


def test_answer_asks_three_siblings_in_one_call_and_falls_back_row_by_row(model, monkeypatch):
    runner = pool.Runner({}, [], {}, {})
    p = _keyed_policy(model)
    forks = [p, p.fork(), p.fork()]
    forks[2].gripper = 1.0
    calls = []
    real = ClipRtPolicy.predict_siblings
    monkeypatch.setattr(ClipRtPolicy, "predict_siblings",
                        lambda self, sib, im, ins: (calls.append(len(sib)), real(self, sib, im, ins))[1])
    twins = []
    for f in forks:
        twin = f.fork()
        twin.gripper = f.gripper
        twins.append(twin)
    live = [_slot(k, f, REFS[k + 1], TASKS[k % 2]) for k, f in enumerate(forks)]
    answers = runner._answer(live)
    assert calls == [3]
    for k in range(3):
        np.testing.assert_allclose(answers[k], twins[k].predict(REFS[k + 1], TASKS[k % 2].instruction), atol=1e-6)
        assert forks[k].gripper == twins[k].gripper
    # one bad row (a float image): the batched call raises, each row is asked alone, only it fails
    calls.clear()
    before = [f.gripper for f in forks]
    live[1].image = REFS[2].astype(np.float32)
    answers = runner._answer(live)
    assert calls == [3] and isinstance(answers[1], ValueError) and forks[1].gripper == before[1]
    for k in (0, 2):
        np.testing.assert_allclose(answers[k], twins[k].predict(REFS[k + 1], TASKS[k % 2].instruction), atol=1e-6)
        assert forks[k].gripper == twins[k].gripper
    # a lone row keeps the plain predict
    calls.clear()
    assert runner._answer(live[:1])[0].shape == (1, 7) and calls == []


class _FakeEnv:
    """A deterministic scene whose frames are ``REFS`` and whose state depends on every action:
    ``s`` advances by 1 for a forward motion, 2 for a backward one, 3 for a gripper command (no
    arm motion), plus 1 while the gripper is closed; success at ``s >= 12 + 3 * init``. Every
    episode's actions are logged, so two evaluations can be compared action by action."""

    log: dict[tuple[int, int], list[tuple[float, ...]]] = {}

    def __init__(self, task: TaskSpec, **render_options) -> None:
        self.task = task

    def reset(self, init_index: int) -> None:
        self.key, self.s, self.goal = (self.task.task_id, init_index), init_index, 12 + 3 * init_index
        _FakeEnv.log[self.key] = []

    def step(self, action: np.ndarray) -> bool:
        a = np.asarray(action, dtype=np.float64)
        _FakeEnv.log[self.key].append(tuple(np.round(a, 6)))
        self.s += (1 if a[0] > 0 else 2 if a[0] < 0 else 3) + (a[6] > 0)
        return self.s >= self.goal

    def render(self) -> dict[str, np.ndarray]:
        return {"agentview": REFS[self.s % len(REFS)]}

    def close(self) -> None:
        pass


def test_evaluation_with_three_envs_gives_one_env_outcomes_with_batched_forks(model, tmp_path, monkeypatch):
    """E = 3 lockstep envs of one worker: one policy built (slots 1, 2 get forks), queries asked
    through predict_siblings, and every episode has the outcome and the very actions that one env
    at a time gives (two tasks x three inits, episodes of different lengths)."""
    from lada.sim.rollout import evaluate, read_records
    monkeypatch.setattr("lada.sim.base.make_env", _FakeEnv)
    groups = []
    real = ClipRtPolicy.predict_siblings
    monkeypatch.setattr(ClipRtPolicy, "predict_siblings",
                        lambda self, sib, im, ins: (groups.append(len(sib)), real(self, sib, im, ins))[1])
    runs = {}
    try:
        for e in (1, 3):
            _FakeEnv.log, groups[:] = {}, []
            factory = _CountingFactory(model)
            evaluate(factory, TASKS, None, workers=0, out_parquet=tmp_path / f"e{e}.parquet", inits=[0, 1, 2],
                     envs_per_worker=e, policy_id="clip-rt-test")
            recs = sorted((r["task_id"], r["init_index"], r["success"], r["steps"], r["failure_reason"])
                          for r in read_records(tmp_path / f"e{e}.parquet"))
            runs[e] = (recs, dict(_FakeEnv.log), factory.built, list(groups))
    finally:
        for cache in pool.LOCAL_CACHES:
            if cache.key is not None and cache.key[0] == "fake_clip_rt":
                cache.drop()
    assert len(runs[1][0]) == 6 and all(r[2] for r in runs[1][0])            # every episode succeeds
    assert len({r[3] for r in runs[1][0]}) > 1                               # ... at different lengths
    assert runs[3][0] == runs[1][0]
    assert runs[3][1] == runs[1][1]                                          # the same actions, step by step
    assert runs[1][2] == runs[3][2] == 1                                     # one policy built; forks after
    assert runs[1][3] == [] and max(runs[3][3]) == 3
