"""CLIP-RT*'s cheaper closed-loop evaluation: the instruction feature is cached (queries stay
bit-identical), and the E lockstep envs of an evaluator worker get forks of one ClipRtPolicy whose
queries are answered by one image-tower forward, each row recording its own fork's gripper command.

No simulator: a tiny random model, and for the evaluator path a fake env."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from lada.actions import canonical_to_osc
from lada.baselines.clip_rt import Vocabulary, context, prompted
from lada.policy import ClipRtPolicy
from lada.sim import pool
from lada.sim.base import EvalProtocol, TaskSpec
from lada.train.augment import center_crop

torch.set_num_threads(1)
S = 64                                   # image side
CROP = 0.9
# x moves by -5, -2, 0, 2 or 5 cm; y, z and yaw have three values, roll and pitch none
VOCAB = Vocabulary(((-0.05, -0.02, 0.0, 0.02, 0.05), (-0.01, 0.0, 0.01), (-0.01, 0.0, 0.01), (0.0,), (0.0,),
                    (-0.1, 0.0, 0.1)))
BACKWARD_5CM, X_STILL, FORWARD_5CM = 0, 2, 4                  # phrase ids of the x group
OPEN, CLOSE = VOCAB.open_id, VOCAB.close_id
_STILL = [sl.start + VOCAB.values[g].index(0.0) for g, sl in enumerate(VOCAB.ids[:6])]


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
# each reference image's phrases: x motion and gripper command; every other axis still
REF_CLASSES = [np.array([x, *_STILL[1:], g]) for x, g in
               ((FORWARD_5CM, OPEN), (X_STILL, CLOSE), (X_STILL, OPEN), (BACKWARD_5CM, CLOSE))]
INSTRUCTIONS = ["open the top drawer", "pick up the bowl", "put the cup on the plate"]


def _keyed_class_text(policy: ClipRtPolicy, instructions: list[str]) -> torch.Tensor:
    """(P, E) phrase features under which ``REFS[j]`` decodes to ``REF_CLASSES[j]`` whatever the
    instruction: a random tiny model's image features barely move between images (cos > 0.99) and
    its own phrase features pick phrases by instruction only, so a test could not tell images
    apart. The rows W solve ``v_j · w_p = [p among REF_CLASSES[j]]`` for the 4 images' features and
    ``t_i · w_p = 0`` for the instructions' text features (linearly independent: an exact solution
    in float64), so in every group image j's own phrase scores 1/|ctx| and every other 0."""
    m = policy.model
    with torch.no_grad():
        v = F.normalize(m.encode_image(m.preprocess(center_crop(torch.from_numpy(np.stack(REFS)), CROP))).double(), dim=-1)
        text = F.normalize(torch.cat([policy._text(s) for s in instructions]).double(), dim=-1)
    feats = torch.cat([v, text])                                                         # (4 + n, E)
    want = torch.zeros(len(feats), VOCAB.size, dtype=torch.float64)
    for j, ids in enumerate(REF_CLASSES):
        want[j, torch.from_numpy(ids)] = 1.0
    return torch.linalg.lstsq(feats, want).solution.T.float()                            # (P, E)


def _policy(model, repeat: int = 1) -> ClipRtPolicy:
    return ClipRtPolicy(model, CROP, repeat=repeat, vocabulary=VOCAB)


def _keyed_policy(model, repeat: int = 1) -> ClipRtPolicy:
    p = _policy(model, repeat)
    p.class_text = _keyed_class_text(p, INSTRUCTIONS)
    for ref, cls in zip(REFS, REF_CLASSES):                 # the keying holds, or the tests mean nothing
        for s in INSTRUCTIONS:
            assert p.classes(torch.from_numpy(ref)[None], [s])[0].tolist() == cls.tolist()
    return p


def _uncached_predict(p: ClipRtPolicy, image: np.ndarray, instruction: str) -> np.ndarray:
    """``ClipRtPolicy.predict`` as it was before the cache: the text tower on every query."""
    m = p.model
    with torch.no_grad():
        x = center_crop(torch.from_numpy(image)[None], p.crop_scale)
        text = m.encode_text(m.tokenize(prompted([instruction])), trim=True)
        ctx = context(m.encode_image(m.preprocess(x)), text).float()
        cls = VOCAB.best(F.normalize(ctx, dim=-1) @ p.class_text.T)
    a = VOCAB.decode(cls)
    p.gripper = float(a[0, 6])
    return canonical_to_osc(np.repeat(a, p.repeat, axis=0))


# ---- the instruction cache ---------------------------------------------------------------------

def test_cached_predict_is_bit_identical_to_the_uncached_one(model, monkeypatch):
    """Two instructions, asked in turns over several steps: every answer and every gripper equals
    the uncached computation's exactly, the cached feature is the tensor a fresh batch-of-one call
    computes, and the text tower runs once per instruction."""
    cached, fresh = _policy(model), _policy(model)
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
    p = _policy(model)
    p.TEXT_CACHE_SIZE = 2
    f = p.fork()
    image = REFS[3]
    for s in INSTRUCTIONS:
        f.predict(image, s)
    assert f.text_cache is p.text_cache and len(p.text_cache) <= 2 and INSTRUCTIONS[-1] in p.text_cache


# ---- forks and their group prediction ----------------------------------------------------------

def test_forks_share_the_model_and_keep_their_own_gripper(model):
    p = _policy(model)
    p.gripper = 1.0
    f = p.fork()
    assert f is not p and f.model is p.model and f.class_text is p.class_text and f.text_cache is p.text_cache
    assert f.family is p.family and f.gripper == 0.0 and p.gripper == 1.0      # a fork starts reset
    g = f.fork()
    f.gripper = g.gripper = 1.0
    f.reset()
    assert f.gripper == 0.0 and g.gripper == 1.0 and p.gripper == 1.0          # reset is per fork
    assert _policy(model).family is not p.family
    assert f.vocabulary is p.vocabulary


@pytest.mark.parametrize("keyed_by", ["image", "instruction"])
def test_predict_siblings_rows_are_each_forks_own_predict(model, keyed_by):
    """3 forks, different images, instructions and recorded grippers, one image-tower forward:
    each row has the phrases and the actions its fork's own ``predict`` gives, and each fork
    records the gripper command its own ``predict`` would. ``image``: phrase features keyed to the
    images (close with the arm still, forward and open, backward and close: the command does not
    depend on the fork's previous gripper); ``instruction``: the policy's own phrase features,
    which a random model answers by instruction."""
    p = _keyed_policy(model, repeat=2) if keyed_by == "image" else _policy(model, repeat=2)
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
        batch_cls = p.classes(torch.from_numpy(images), instructions)
        alone_cls = [p.classes(torch.from_numpy(images[i])[None], [instructions[i]])[0].tolist() for i in range(3)]
    assert batch_cls.tolist() == alone_cls
    if keyed_by == "image":
        assert alone_cls == [REF_CLASSES[k].tolist() for k in (1, 0, 3)]
    else:
        assert len({tuple(c) for c in alone_cls}) > 1  # the instructions do lead to different motions
    for i in range(3):
        np.testing.assert_allclose(batch[i], expected[i], atol=1e-6)
        assert forks[i].gripper == refs[i].gripper
    if keyed_by == "image":
        assert [f.gripper for f in forks] == [1.0, 0.0, 1.0]               # fork 1 opens from closed
        assert batch[:, 0, 6].tolist() == [1.0, -1.0, 1.0]                 # OSC gripper: +1 closed
        assert batch[1, 0, 0] == 1.0 and batch[2, 0, 0] == -1.0 and batch[0, 0, 0] == 0.0   # 5 cm = full scale
    assert p.gripper == 0.0                            # not among the siblings asked: untouched


def test_predict_siblings_refuses_strangers_and_repeats_and_changes_nothing_when_it_raises(model):
    p = _policy(model)
    f, stranger = p.fork(), _policy(model)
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


def test_answer_passes_the_wrist_frames_and_states_to_the_siblings(tmp_path, monkeypatch):
    """A CLIP-RT* policy reading the wrist frame and state (issue 39): the lockstep rows' extras reach
    ``predict_siblings`` stacked, in one call, and each row's answer is its own ``predict``."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent))
    from train_fixtures import random_obs_checkpoint

    from lada.policy import load_policy
    p = load_policy(random_obs_checkpoint(tmp_path / "model.pt", objective="clip_rt"))
    forks = [p, p.fork(), p.fork()]
    seen = []
    real = ClipRtPolicy.predict_siblings
    monkeypatch.setattr(ClipRtPolicy, "predict_siblings",
                        lambda self, sib, im, ins, **kw: (seen.append(sorted((k, v.shape) for k, v in kw.items())),
                                                          real(self, sib, im, ins, **kw))[1])
    rng = np.random.default_rng(3)
    live = []
    for k, f in enumerate(forks):
        slot = _slot(k, f, REFS[k], TASKS[k % 2])
        slot.extras = {"wrist_image": rng.integers(0, 256, (S, S, 3), dtype=np.uint8),
                       "state": rng.normal(0, 1, 8).astype(np.float32)}
        live.append(slot)
    twins = [f.fork() for f in forks]
    answers = pool.Runner({}, [], {}, {})._answer(live)
    assert seen == [[("states", (3, 8)), ("wrist_images", (3, S, S, 3))]]
    for k in range(3):
        np.testing.assert_allclose(answers[k], twins[k].predict(REFS[k], TASKS[k % 2].instruction, **live[k].extras),
                                   atol=1e-6)
