"""Observation inputs beyond one agentview frame (``ModelConfig.inputs``: wrist_image, state), a
model choice that is off by default: the config, the model's zero-start heads, the fine-tuning
data, the checkpoint round trip, the feature cache and the evaluator's episode loop.
The server's side is in tests/test_serve.py."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from train_fixtures import PretrainItems, tiny_l1_checkpoint, write_frames  # noqa: E402

from lada.model import LadaModel, ModelConfig, SpatialProjection  # noqa: E402

torch.set_num_threads(1)
ALL = ("image", "wrist_image", "state")
TINY = dict(batch_size=8, steps=2, eval_every=100, eval_batches=1, checkpoint_every=100, optim={"warmup_steps": 1})
TOWERS = dict(clip_model="lada-effnet-minilm", pretrained="wheels", freeze="towers", hidden_dim=64, chunk=4)


def _frames(n=3, size=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, size, size, 3), dtype=torch.uint8, generator=g)


# ---- config ---------------------------------------------------------------------------------------

def test_config_validates_inputs_and_round_trips():
    assert ModelConfig().inputs == ("image",) and ModelConfig().state_dim == 8
    c = ModelConfig.from_params({"inputs": ["state", "image", "wrist_image"]})        # a params list, any order
    assert c.inputs == ALL and isinstance(c.inputs, tuple)
    assert c.to_dict()["inputs"] == list(ALL) and ModelConfig.from_params(c.to_dict()) == c
    assert ModelConfig.from_params({"inputs": ["image", "state"]}) == ModelConfig(inputs=("state", "image"))
    old = {k: v for k, v in ModelConfig().to_dict().items() if k not in ("inputs", "state_dim")}
    assert ModelConfig.from_params(old).inputs == ("image",)                       # a checkpoint before inputs
    for bad, match in ((["image", "depth"], "unknown input 'depth'"), (["wrist_image"], "must include 'image'"),
                       ("image", "must be a list"), (["image", "image"], "twice")):
        with pytest.raises(ValueError, match=match):
            ModelConfig(inputs=bad)
    with pytest.raises(ValueError, match="state_dim"):
        ModelConfig(state_dim=0)
    from lada.train import FinetuneConfig
    f = FinetuneConfig(model={"inputs": ["image", "wrist_image"]})
    assert f.model.inputs == ("image", "wrist_image")
    assert FinetuneConfig.from_dict(f.to_dict()).model == f.model


# ---- the model ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_pair():
    """(image-only model, a model reading all three inputs), of one seed: every shared weight equal."""
    torch.manual_seed(0)
    m0 = LadaModel(ModelConfig(chunk=4)).eval()
    torch.manual_seed(0)
    m1 = LadaModel(ModelConfig(chunk=4, inputs=ALL)).eval()
    return m0, m1


def test_embed_obs_with_inputs_off_is_embed_bit_for_bit(tiny_pair):
    m0, _ = tiny_pair
    images, texts = _frames(), ["open the drawer", "pick up the bowl", "open the drawer"]
    with torch.no_grad():
        ref = m0.adapter(m0.fuse(m0.image_features(images), m0.embed_texts(texts)))   # the formula before inputs
        assert torch.equal(m0.embed(images, texts), ref)
        assert torch.equal(m0.embed_obs(images, texts), ref)
    assert not any(k.startswith(("wrist_head.", "state_proj.")) for k in m0.state_dict())
    with pytest.raises(ValueError, match="does not read"):
        m0.embed_obs(images, texts, inputs=("image", "state"))


def test_zero_initialised_heads_start_as_the_image_only_model(tiny_pair):
    m0, m1 = tiny_pair
    images, texts = _frames(), ["open the drawer"] * 3
    wrist, state = _frames(seed=1), torch.randn(3, 8)
    shared = {k: v for k, v in m1.state_dict().items() if not k.startswith(("wrist_head.", "state_proj."))}
    assert all(torch.equal(v, m0.state_dict()[k]) for k, v in shared.items())
    with torch.no_grad():
        a0 = m0.embed(images, texts)
        assert torch.equal(m1.embed_obs(images, texts, wrist=wrist, state=state), a0)
        assert torch.equal(m1.embed_obs(images, texts, inputs=("image",)), a0)    # pretraining's reading
    for kw, name in (({"state": state}, "wrist_image"), ({"wrist": wrist}, "state")):
        with pytest.raises(ValueError, match=name):
            m1.embed_obs(images, texts, **kw)
    with pytest.raises(ValueError, match="wrist_image"):
        m1.embed(images, texts)
    with pytest.raises(ValueError, match=r"\(B, 8\)"):
        m1.embed_obs(images, texts, wrist=wrist, state=torch.randn(3, 7))
    # both heads get a gradient at their zero start, and then each input changes the embedding
    m = LadaModel(ModelConfig(chunk=4, inputs=ALL)).train()
    m.embed_obs(images, texts, wrist=wrist, state=state).pow(2).sum().backward()
    assert m.wrist_head.weight.grad.abs().sum() > 0 and m.state_proj.weight.grad.abs().sum() > 0
    with torch.no_grad():
        m1b = LadaModel(ModelConfig(chunk=4, inputs=ALL)).eval()
        m1b.load_state_dict(m1.state_dict())
        m1b.wrist_head.weight.normal_(0, 0.1)
        m1b.state_proj.weight.normal_(0, 0.1)
        base = m1b.embed_obs(images, texts, wrist=wrist, state=state)
        assert not torch.equal(m1b.embed_obs(images, texts, wrist=_frames(seed=2), state=state), base)
        assert not torch.equal(m1b.embed_obs(images, texts, wrist=wrist, state=state + 1), base)


@pytest.mark.parametrize("pool", ["avg", "spatial"])
def test_tower_wrist_head_is_the_agentview_heads_kind_and_reads_cached_features(pool):
    torch.manual_seed(0)
    m0 = LadaModel(ModelConfig(**TOWERS, image_pool=pool)).eval()
    torch.manual_seed(0)
    m = LadaModel(ModelConfig(**TOWERS, image_pool=pool, inputs=("image", "wrist_image"))).eval()
    assert type(m.wrist_head) is type(m.clip.visual.head)
    assert isinstance(m.wrist_head, SpatialProjection) == (pool == "spatial")
    assert not any(p.requires_grad for p in m.clip.visual.trunk.parameters())          # the shared trunk: frozen
    assert all(p.requires_grad for p in m.wrist_head.parameters())
    images, wrist, texts = _frames(2, 128), _frames(2, 128, seed=1), ["open the drawer"] * 2
    with torch.no_grad():
        cached = m.trunk_image_features(m.preprocess(wrist))                            # what the cache holds
        assert torch.equal(m.wrist_features(wrist), torch.zeros(2, m.embed_dim))
        m.wrist_head.load_state_dict({k: torch.randn_like(v) for k, v in m.wrist_head.state_dict().items()})
        torch.testing.assert_close(m.wrist_features(cached), m.wrist_features(wrist), atol=1e-4, rtol=1e-4)
        m.wrist_head.load_state_dict(LadaModel(ModelConfig(**TOWERS, image_pool=pool, inputs=("image", "wrist_image")))
                                     .wrist_head.state_dict())                            # zero again
        assert torch.equal(m.embed_obs(images, texts, wrist=wrist), m0.embed(images, texts))


# ---- training data ----------------------------------------------------------------------------------

def _decoded(data, size):
    from lada.data.frames import decode_resize
    return decode_resize(data, size)


def test_finetune_dataset_yields_the_recorded_inputs_and_standardises_on_the_training_split(tmp_path):
    from lada.data.frames import FinetuneDataset, heldout_mask
    write_frames(tmp_path / "f", episodes=6, steps=8, size=32, wrist=True, state=True)
    t = pq.read_table(tmp_path / "f" / "part-00000.parquet")
    expect = {_decoded(i, 32).numpy().tobytes(): (w, np.asarray(s, np.float32))
              for i, w, s in zip(t.column("image").to_pylist(), t.column("wrist_image").to_pylist(),
                                 t.column("state").to_pylist())}
    ds = FinetuneDataset({"fx": str(tmp_path / "f")}, image_size=32, chunk=4, heldout_fraction=0.3, inputs=ALL)
    items = list(ds)
    assert items and all(set(it) >= {"image", "wrist_image", "state"} for it in items)
    for it in items:
        w, s = expect[it["image"].numpy().tobytes()]
        assert it["wrist_image"].dtype == torch.uint8 and torch.equal(it["wrist_image"], _decoded(w, 32))
        assert it["state"].dtype == torch.float32 and np.array_equal(it["state"].numpy(), s)
    train = ~heldout_mask(t.column("episode_id").to_pylist(), 0.3)
    states = np.stack(t.column("state").to_pylist())[train].astype(np.float64)
    got = ds.state_stats()
    np.testing.assert_allclose(got["mean"], states.mean(0), rtol=1e-6)
    np.testing.assert_allclose(got["std"], states.std(0), rtol=1e-6)
    plain = list(FinetuneDataset({"fx": str(tmp_path / "f")}, image_size=32, chunk=4, heldout_fraction=0.3))
    assert all("wrist_image" not in it and "state" not in it for it in plain)     # inputs off: as before


def test_a_frame_without_a_needed_input_is_named(tmp_path):
    from lada.data.frames import FinetuneDataset
    d = tmp_path / "f"
    write_frames(d, episodes=4, steps=4, size=32, state=True)                       # no wrist camera
    with pytest.raises(ValueError, match=rf"{d}: episode 'ep\d+' step \d+: no wrist_image"):
        list(FinetuneDataset({"fx": str(d)}, image_size=32, chunk=2, heldout_fraction=0.0,
                             inputs=("image", "wrist_image")))
    t = pq.read_table(d / "part-00000.parquet")
    states = t.column("state").to_pylist()
    states[1 * 4 + 3] = None                                                        # ep001 step 3
    pq.write_table(t.set_column(t.schema.get_field_index("state"), "state", pa.array(states, pa.list_(pa.float32()))),
                   d / "part-00000.parquet", row_group_size=8)
    ds = FinetuneDataset({"fx": str(d)}, image_size=32, chunk=2, heldout_fraction=0.0, inputs=("image", "state"))
    with pytest.raises(ValueError, match=rf"{d}: episode 'ep001' step 3: no state"):
        ds.state_stats()
    with pytest.raises(ValueError, match="episode 'ep001' step 3"):
        list(ds)
    with pytest.raises(ValueError, match="state has 8 entries, the model reads 7"):
        FinetuneDataset({"fx": str(d)}, image_size=32, chunk=2, heldout_fraction=0.0, inputs=("image", "state"),
                        state_dim=7, instructions=[t.column("instruction")[0].as_py()]).state_stats()


# ---- fine-tuning, checkpoint, policy -------------------------------------------------------------

def _train(tmp_path, monkeypatch, inputs, **extra):
    from lada.train import FinetuneConfig, finetune
    from train_fixtures import record_finetune_objectives
    made = record_finetune_objectives(monkeypatch)
    frames = tmp_path / "frames"
    write_frames(frames, episodes=6, steps=8, size=32, wrist=True, state=True)
    extra = {"objective": "l1", **extra}
    cfg = FinetuneConfig(model={"chunk": 4, "inputs": list(inputs)}, sources={"fx": str(frames)},
                         heldout_fraction=0.2, **TINY, **extra)
    finetune(cfg, tmp_path / "run")
    return made[0], cfg, tmp_path / "run" / "model.pt"


def test_checkpoint_round_trip_rebuilds_the_policy_with_its_state_stats(tmp_path, monkeypatch):
    from lada.actions import canonical_to_osc
    from lada.data.frames import FinetuneDataset
    from lada.policy import LadaPolicy, checkpoint_inputs, load_policy
    from lada.train.augment import center_crop
    from lada.train.normalize import ActionNormalizer, StateNormalizer
    writer, cfg, path = _train(tmp_path, monkeypatch, ALL)
    ck = torch.load(path, weights_only=True)
    assert ck["config"]["model"]["inputs"] == list(ALL)
    stats = FinetuneDataset(dict(cfg.sources), chunk=4, heldout_fraction=0.2, inputs=ALL).state_stats()
    assert ck["state_stats"] == stats
    assert ck["model"]["wrist_head.weight"].abs().sum() > 0 and ck["model"]["state_proj.weight"].abs().sum() > 0
    policy = load_policy(path)
    assert isinstance(policy, LadaPolicy) and policy.inputs == ALL and checkpoint_inputs(path) == ALL
    assert policy.state_normalizer.stats == stats
    rng = np.random.default_rng(0)
    image, wrist = (rng.integers(0, 256, (80, 80, 3), dtype=np.uint8) for _ in range(2))
    state = (rng.normal(0, 0.1, 8) + np.arange(8)).astype(np.float32)
    m = writer.model.eval()
    with torch.no_grad():
        s = torch.from_numpy(StateNormalizer(stats).normalize(state[None]))
        A = m.embed_obs(center_crop(torch.from_numpy(image)[None], 0.9), ["open the drawer"],
                        wrist=torch.from_numpy(wrist)[None], state=s)
        y = m.predict_actions(A)[0].numpy()
    expected = canonical_to_osc(ActionNormalizer(ck["action_stats"], ck["normalization"]).unnormalize(y))
    got = policy.predict(image, "open the drawer", wrist_image=wrist, state=state)
    np.testing.assert_array_equal(got, expected)
    batch = policy.predict_batch(np.stack([image, wrist]), ["open the drawer", "x"], wrist_images=np.stack([wrist, image]),
                                 states=np.stack([state, state + 1]))
    np.testing.assert_allclose(batch[0], got, atol=1e-6)
    with pytest.raises(ValueError, match="wrist_image"):
        policy.predict(image, "open the drawer", state=state)
    with pytest.raises(ValueError, match="state"):
        policy.predict(image, "open the drawer", wrist_image=wrist)
    with pytest.raises(ValueError, match=r"state must be \(8,\)"):
        policy.predict(image, "open the drawer", wrist_image=wrist, state=state[:7])
    ck.pop("state_stats")
    torch.save(ck, tmp_path / "nostats.pt")
    with pytest.raises(ValueError, match="state_stats"):
        LadaPolicy.from_checkpoint(tmp_path / "nostats.pt")


def test_a_checkpoint_written_before_inputs_loads_as_image_only(tmp_path):
    from lada.policy import LadaPolicy, checkpoint_inputs
    path = tiny_l1_checkpoint(tmp_path / "run")
    ck = torch.load(path, weights_only=True)
    for k in ("inputs", "state_dim"):
        ck["config"]["model"].pop(k)
    torch.save(ck, tmp_path / "old.pt")
    policy = LadaPolicy.from_checkpoint(tmp_path / "old.pt")
    assert policy.inputs == ("image",) and checkpoint_inputs(tmp_path / "old.pt") == ("image",)
    image = np.zeros((64, 64, 3), np.uint8)
    np.testing.assert_array_equal(policy.predict(image, "x"), LadaPolicy.from_checkpoint(path).predict(image, "x"))


def test_pretraining_leaves_the_new_inputs_out_and_fine_tuning_adds_them(tmp_path):
    from lada.train import FinetuneConfig, PretrainConfig, finetune, pretrain
    for inputs in (("image",), ALL):
        pretrain(PretrainConfig(model={"chunk": 4, "inputs": list(inputs)}, **TINY), tmp_path / f"pre{len(inputs)}",
                 train_data=PretrainItems(16), heldout_data=PretrainItems(8, seed=1))
    ck = torch.load(tmp_path / "pre3" / "model.pt", weights_only=True)
    assert not ck["model"]["wrist_head.weight"].any() and not ck["model"]["state_proj.weight"].any()   # frozen at 0
    # an image-only pretraining checkpoint starts a fine-tune that reads the wrist frame and state
    frames = tmp_path / "frames"
    write_frames(frames, episodes=6, steps=8, size=32, wrist=True, state=True)
    out = finetune(FinetuneConfig(pretrained=str(tmp_path / "pre1" / "model.pt"), sources={"fx": str(frames)},
                                  model={"chunk": 4, "inputs": list(ALL)}, heldout_fraction=0.2, **TINY),
                   tmp_path / "ft")
    assert np.isfinite(out["heldout"]["l1"])
    assert torch.load(tmp_path / "ft" / "model.pt", weights_only=True)["model"]["wrist_head.weight"].any()


def test_clip_rt_reads_and_trains_the_inputs_as_lada_does(tmp_path, monkeypatch):
    """CLIP-RT* reads LaDA's observations (issue 39): its fine-tuning trains the inputs' heads, its
    context starts as the image-only one (zero heads), and its checkpoint rebuilds a policy that
    reads them, in one query and in a batch of siblings alike."""
    from lada.baselines.clip_rt import context
    from lada.obs_inputs import add_inputs
    from lada.policy import ClipRtPolicy, checkpoint_inputs, load_policy
    from lada.train.objectives import FinetuneObjective
    torch.manual_seed(0)
    m = LadaModel(ModelConfig(chunk=4, inputs=ALL)).eval()
    obj = FinetuneObjective(m, "clip_rt")
    assert all(p.requires_grad for n, p in m.named_parameters() if n.startswith(("wrist_head.", "state_proj.")))
    assert obj.family.inputs(m.cfg.inputs) == ALL
    x, w, st = _frames(2), _frames(2, seed=1), torch.randn(2, 8)
    with torch.no_grad():
        plain = context(m.image_features(x), m.embed_texts(obj.family.prompt(["x", "y"]), trim=True))
        np.testing.assert_array_equal(obj.embed(x, ["x", "y"], wrist=w, state=st).numpy(), plain.numpy())  # zero start
    with pytest.raises(ValueError, match="wrist_image"):
        obj.embed(x, ["x", "y"], state=st)
    writer, cfg, path = _train(tmp_path, monkeypatch, ALL, objective="clip_rt")
    ck = torch.load(path, weights_only=True)
    assert ck["objective_name"] == "clip_rt" and ck["state_stats"]
    assert ck["model"]["wrist_head.weight"].abs().sum() > 0 and ck["model"]["state_proj.weight"].abs().sum() > 0
    policy = load_policy(path)
    assert isinstance(policy, ClipRtPolicy) and policy.inputs == ALL and checkpoint_inputs(path) == ALL
    rng = np.random.default_rng(0)
    image, wrist, wrist2 = (rng.integers(0, 256, (80, 80, 3), dtype=np.uint8) for _ in range(3))
    state = (rng.normal(0, 0.1, 8) + np.arange(8)).astype(np.float32)
    got = policy.predict(image, "open the drawer", wrist_image=wrist, state=state)
    assert got.shape == (1, 7)
    a, b = policy.fork(), policy.fork()
    batch = policy.predict_siblings([a, b], np.stack([image, image]), ["open the drawer"] * 2,
                                    wrist_images=np.stack([wrist, wrist2]), states=np.stack([state, state + 3]))
    np.testing.assert_allclose(batch[0], got, atol=1e-6)
    # the wrist frame and the state are read: other ones change the context
    pm = policy.model
    with torch.no_grad():
        v = pm.image_features(torch.from_numpy(image)[None])
        c0, c1 = (context(add_inputs(pm, v, torch.from_numpy(wv)[None],
                                     torch.from_numpy(policy.state_normalizer.normalize(sv[None])), ALL),
                          policy._text("open the drawer")) for wv, sv in ((wrist, state), (wrist2, state + 3)))
    assert (c0 - c1).abs().max() > 1e-4
    with pytest.raises(ValueError, match="ClipRtPolicy: the model reads state"):
        policy.predict(image, "open the drawer", wrist_image=wrist)
    # the published baseline: a model of the agentview frame only needs nothing else
    _, _, path1 = _train(tmp_path / "one", monkeypatch, ("image",), objective="clip_rt")
    one = load_policy(path1)
    assert one.inputs == ("image",) and one.predict(image, "open the drawer").shape == (1, 7)


# ---- the feature cache ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def towers_model():
    torch.manual_seed(0)
    return LadaModel(ModelConfig(**TOWERS)).eval()


def test_feature_cache_holds_the_wrist_frames_too(tmp_path, towers_model):
    from lada.data.features import FeatureCache, compute_features, image_key
    frames = tmp_path / "frames"
    write_frames(frames, episodes=4, steps=4, size=32, wrist=True)
    meta = compute_features(frames, towers_model, tmp_path / "cache", batch_size=16)
    t = pq.read_table(frames / "part-00000.parquet")
    images, wrists = t.column("image").to_pylist(), t.column("wrist_image").to_pylist()
    assert (meta["frames"], meta["wrist_frames"]) == (16, 16)
    assert meta["distinct_frames"] == len({image_key(b) for b in images + wrists})
    cache = FeatureCache({"fx": tmp_path / "cache"})
    live = towers_model.trunk_image_features(towers_model.preprocess(torch.stack([_decoded(b, 128) for b in wrists[:4]])))
    assert (torch.stack([cache.get(b) for b in wrists[:4]]) - live).abs().max().item() < 1e-4
    assert cache.get(images[0]).shape == (towers_model.trunk_feature_dim,)
    # frames without a wrist camera: the table it always was
    write_frames(tmp_path / "plain", episodes=4, steps=4, size=32)
    meta = compute_features(tmp_path / "plain", towers_model, tmp_path / "plain_cache", batch_size=16)
    assert meta["wrist_frames"] == 0 and len(FeatureCache({"p": tmp_path / "plain_cache"})) == meta["distinct_frames"]


def test_finetune_reads_cached_wrist_features_as_the_frames_give(tmp_path):
    from lada.data.features import compute_features
    from lada.train import FinetuneConfig, finetune
    frames = tmp_path / "labelled" / "fx"
    write_frames(frames, episodes=6, steps=8, size=32, wrist=True, state=True)
    mcfg = ModelConfig(**TOWERS, inputs=ALL)
    torch.manual_seed(0)
    compute_features(frames, LadaModel(mcfg).eval(), tmp_path / "features" / "fx")
    curves = {}
    for name, root in (("frames", None), ("cache", str(tmp_path / "features"))):
        rows = []
        cfg = FinetuneConfig(sources={"fx": str(frames)}, model=mcfg, steps=3, batch_size=8, eval_every=3,
                             eval_batches=1, checkpoint_every=3, heldout_fraction=0.2, augment={"enabled": False},
                             feature_root=root, decode_cache_mb=0.0)
        finetune(cfg, tmp_path / name, log_fn=lambda m, s, rows=rows: rows.append(m.get("L1")))
        curves[name] = [v for v in rows if v is not None]
    assert len(curves["frames"]) == 3
    np.testing.assert_allclose(curves["cache"], curves["frames"], rtol=1e-4)


# ---- the evaluator ----------------------------------------------------------------------------------

S = 32


def _img(v: int) -> np.ndarray:
    return np.full((S, S, 3), v % 256, np.uint8)


class _ObsEnv:
    """A scene whose agentview frame, wrist frame and robot state follow a counter ``s`` that the
    actions move (success at s >= 6); the wrist camera is rendered only with ``wrist=True``."""

    def __init__(self, task, wrist=False, **render_options):
        self.task, self.wrist = task, wrist

    def reset(self, init_index):
        self.s = float(init_index)

    def step(self, action):
        self.s += 1.0 + float(np.asarray(action)[0] > 0)
        return self.s >= 6

    def render(self):
        views = {"agentview": _img(int(self.s))}
        if self.wrist:
            views["robot0_eye_in_hand"] = _img(100 + int(self.s))
        return views

    def robot_state(self):
        return np.full(8, self.s, np.float32)

    def close(self):
        pass


class _NoStateEnv(_ObsEnv):
    @property
    def robot_state(self):                      # an env of another simulator: no such method
        raise AttributeError("robot_state")


class _ObsPolicy:
    """Reads all three inputs; logs every query (with whether it came batched) and checks that the
    frames and state it gets belong together. Its own factory; ``inputs`` says what it reads."""

    inputs = ALL
    log: list = []

    def __call__(self):
        return self

    def _one(self, image, wrist, state, batched):
        s = int(state[0])
        assert int(image[0, 0, 0]) == s and int(wrist[0, 0, 0]) == 100 + s
        _ObsPolicy.log.append((s, batched))
        return np.tile([[1.0 if s % 2 else -1.0, 0, 0, 0, 0, 0, -1]], (2, 1))

    def predict(self, image, instruction, wrist_image=None, state=None):
        return self._one(image, wrist_image, state, False)

    def predict_batch(self, images, instructions, wrist_images=None, states=None):
        return np.stack([self._one(i, w, s, True) for i, w, s in zip(images, wrist_images, states)])

    def identity(self):
        return "obs-policy"


class _ImageOnly:
    """predict takes (image, instruction) only: an extra keyword would be a TypeError."""

    def __call__(self):
        return self

    def predict(self, image, instruction):
        return np.tile([[1.0, 0, 0, 0, 0, 0, -1]], (2, 1))


@pytest.fixture
def obs_suite(monkeypatch):
    from lada.sim import pool
    from lada.sim.base import EvalProtocol, TaskSpec
    monkeypatch.setattr("lada.sim.base.make_env", _ObsEnv)
    proto = EvalProtocol(max_steps=20, num_wait_steps=0, image_size=S, action_chunk=2)
    yield [TaskSpec("fake_obs", t, f"task{t}", "do it", 3, proto) for t in range(2)]
    for cache in pool.LOCAL_CACHES:
        if cache.key is not None and cache.key[0] == "fake_obs":
            cache.drop()


def test_the_evaluator_renders_and_passes_the_inputs_a_policy_reads(obs_suite, tmp_path):
    from lada.sim.rollout import EvalRequest, evaluate, evaluate_all, read_records
    runs = {}
    for e in (1, 3):
        _ObsPolicy.log = []
        out = evaluate(_ObsPolicy(), obs_suite, None, workers=0, out_parquet=tmp_path / f"e{e}.parquet",
                       inits=[0, 1, 2], envs_per_worker=e)
        assert all(p["wrist"] for p in out["protocol"].values())                 # rendered for it
        recs = sorted((r["task_id"], r["init_index"], r["success"], r["steps"], r["failure_reason"])
                      for r in read_records(tmp_path / f"e{e}.parquet"))
        runs[e] = (recs, sorted(s for s, _ in _ObsPolicy.log), {b for _, b in _ObsPolicy.log})
    assert len(runs[1][0]) == 6 and all(r[2] and r[4] == "" for r in runs[1][0])
    assert runs[3][0] == runs[1][0] and runs[3][1] == runs[1][1]
    assert runs[1][2] == {False} and True in runs[3][2]                          # E = 3 asked predict_batch
    # a policy of (image, instruction) keeps its two-argument call and its protocol
    out = evaluate(_ImageOnly(), obs_suite[:1], None, workers=0, out_parquet=tmp_path / "plain.parquet", inits=[0])
    assert out["overall"]["episodes"] == 1 and not out["protocol"]["fake_obs"]["wrist"]
    assert read_records(tmp_path / "plain.parquet")[0]["failure_reason"] == ""
    # inputs it cannot be given fail its episodes, saying why
    evaluate_all([EvalRequest("nowrist", _ObsPolicy(), obs_suite[:1], tmp_path / "nowrist.parquet", [0],
                              inputs=("image",))], None, workers=0)
    assert "renders no wrist camera" in read_records(tmp_path / "nowrist.parquet")[0]["failure_reason"]


def test_a_state_policy_on_an_env_without_robot_state_fails_its_episode(obs_suite, tmp_path, monkeypatch):
    from lada.sim.rollout import evaluate, read_records
    monkeypatch.setattr("lada.sim.base.make_env", _NoStateEnv)
    evaluate(_ObsPolicy(), obs_suite[:1], None, workers=0, out_parquet=tmp_path / "e.parquet", inits=[0])
    assert "has no robot_state" in read_records(tmp_path / "e.parquet")[0]["failure_reason"]


def test_factory_inputs_asks_checkpoints_and_factories(tmp_path):
    import functools

    from lada.policy import PolicyFactory, load_policy
    from lada.sim.episode import ConstantPolicy, factory_inputs
    from train_fixtures import random_obs_checkpoint
    ck = random_obs_checkpoint(tmp_path / "obs.pt")
    plain = tiny_l1_checkpoint(tmp_path / "plain")
    assert factory_inputs(functools.partial(load_policy, str(ck))) == ALL
    assert factory_inputs(PolicyFactory(ck)) == ALL
    assert factory_inputs(functools.partial(load_policy, str(plain))) == ("image",)
    assert factory_inputs(ConstantPolicy()) == ("image",)
    assert factory_inputs(functools.partial(load_policy, str(tmp_path / "missing.pt"))) == ("image",)
