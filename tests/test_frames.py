"""Training datasets over labelled frames: shapes, dtypes, splits, sharding, determinism."""

from __future__ import annotations

from collections import Counter

import numpy as np
import polars as pl
import pytest
import torch
from torch.utils.data import DataLoader

from lada.data.frames import FinetuneDataset, PretrainDataset, collate, heldout_mask
from lada.data.ingest import IngestConfig, ingest
from lada.data.label import label_frames
from lada.data.oxe import get_entry
from test_ingest import write_dataset


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("frames")
    out = {}
    for name, n, seed in (("a", 24, 0), ("b", 12, 1)):
        vdir = write_dataset(root / f"src_{name}", n, per_shard=6, seed=seed)
        ingest(vdir, get_entry("libero_sim"), root / f"f_{name}", dataset=name,
               cfg=IngestConfig(rows_per_group=16, rows_per_part=64))
        label_frames(root / f"f_{name}", root / f"l_{name}", figure=False)
        out[name] = str(root / f"l_{name}")
    return out


def frame_table(d: str) -> pl.DataFrame:
    return pl.read_parquet(f"{d}/part-*.parquet")


def test_pretrain_items_have_documented_shapes(sources):
    ds = PretrainDataset(sources, None, image_size=20, seed=0, shuffle_buffer=8, heldout_fraction=0.2)
    items = list(ds)
    it = items[0]
    assert it["image"].shape == (20, 20, 3) and it["image"].dtype == torch.uint8
    assert isinstance(it["instruction"], str) and isinstance(it["description"], str)
    for k in ("translation", "rotation", "gripper"):
        assert it[k].dtype == torch.int64 and it[k].shape == ()
    assert it["action"].shape == (7,) and it["action"].dtype == torch.float32
    assert it["prev_gripper"].dtype == torch.float32 and it["prev_gripper"].shape == ()
    batch = collate(items[:5])
    assert batch["image"].shape == (5, 20, 20, 3) and batch["translation"].shape == (5,)
    assert isinstance(batch["description"], list) and len(batch["description"]) == 5
    # unweighted train + heldout = every row exactly once, split by episode
    held = list(PretrainDataset(sources, None, image_size=20, seed=0, split="heldout", heldout_fraction=0.2))
    total = sum(frame_table(d).height for d in sources.values())
    assert len(items) + len(held) == total and len(held) > 0
    full = pl.concat([frame_table(d) for d in sources.values()])
    hm = heldout_mask(full["episode_id"].to_list(), 0.2)
    assert len(held) == int(hm.sum())
    # labels and previous gripper agree with the table
    by_desc = dict(zip(full["description"], full["translation"]))
    assert all(by_desc[i["description"]] == int(i["translation"]) for i in items)
    prev = full.with_columns(pl.col("action").arr.get(6).shift(1).over("episode_id").alias("pg"))
    prev = prev.with_columns(pl.when(pl.col("step") == 0).then(pl.col("action").arr.get(6))
                             .otherwise(pl.col("pg")).alias("pg"))
    want = Counter(zip(prev["description"], prev["pg"].round(3)))
    got = Counter((i["description"], round(float(i["prev_gripper"]), 3)) for i in items + held)
    assert got == want


def test_pretrain_is_deterministic_and_shards_over_workers_and_ranks(sources):
    mk = lambda **kw: PretrainDataset(sources, None, image_size=8, seed=3, shuffle_buffer=16, **kw)  # noqa: E731
    key = lambda it: (it["description"], tuple(it["action"].tolist()))  # noqa: E731
    a = [key(i) for i in mk()]
    assert a == [key(i) for i in mk()]
    other = PretrainDataset(sources, None, image_size=8, seed=4, shuffle_buffer=16)
    assert a != [key(i) for i in other]
    loader = DataLoader(mk(), batch_size=None, num_workers=2)
    assert Counter(key(i) for i in loader) == Counter(a)
    ranks = [Counter(key(i) for i in mk(rank=r, world_size=2)) for r in range(2)]
    assert ranks[0] + ranks[1] == Counter(a) and not (set(ranks[0]) & set(ranks[1]))


def test_pretrain_weights_set_the_mixture(sources):
    ds = PretrainDataset(sources, {"a": 1.0, "b": 3.0}, image_size=8, seed=0, shuffle_buffer=4,
                         heldout_fraction=0.0)
    names = Counter()
    first_instr = {frame_table(d)["episode_id"][0].split("/")[0]: n for n, d in sources.items()}
    items = list(ds)
    n_rows = sum(frame_table(d).height for d in sources.values())
    assert abs(len(items) - n_rows) <= 1
    # sources a and b are told apart by the dataset prefix of their episodes' descriptions: use actions
    acts_b = {tuple(r) for r in np.stack(frame_table(sources["b"])["action"].to_numpy()).round(6).tolist()}
    for it in items:
        names["b" if tuple(np.round(it["action"].numpy(), 6).tolist()) in acts_b else "a"] += 1
    assert 0.65 < names["b"] / len(items) < 0.85 and first_instr
    with pytest.raises(ValueError, match="weights must name exactly"):
        PretrainDataset(sources, {"a": 1.0}, image_size=8, seed=0)


def test_finetune_chunks_masks_and_filters(sources):
    K = 4
    ds = FinetuneDataset({"a": sources["a"]}, image_size=12, chunk=K, seed=0, split="train",
                         heldout_fraction=0.0, shuffle_buffer=1)
    items = list(ds)
    t = frame_table(sources["a"])
    assert len(items) == t.height
    it = items[0]
    assert it["image"].shape == (12, 12, 3) and it["image"].dtype == torch.uint8
    assert it["actions"].shape == (K, 7) and it["actions"].dtype == torch.float32
    assert it["mask"].shape == (K,) and it["mask"].dtype == torch.bool
    acts = {}
    for row in t.iter_rows(named=True):
        acts.setdefault(row["episode_id"], []).append(row["action"])
    # reference chunks from the table, per episode
    ref = Counter()
    for eid, a in acts.items():
        a = np.asarray(a, np.float32)
        for s in range(len(a)):
            idx = np.minimum(np.arange(s, s + K), len(a) - 1)
            ref[(a[idx].round(6).tobytes(), tuple(np.arange(s, s + K) < len(a)))] += 1
    got = Counter((i["actions"].numpy().round(6).tobytes(), tuple(i["mask"].tolist())) for i in items)
    assert got == ref
    assert any(not i["mask"].all() for i in items)
    instr = sorted(t["instruction"].unique().to_list())
    only = list(FinetuneDataset({"a": sources["a"]}, image_size=12, chunk=K, seed=0,
                                heldout_fraction=0.0, instructions=[instr[0]]))
    assert {i["instruction"] for i in only} == {instr[0]}
    assert len(only) == t.filter(pl.col("instruction") == instr[0]).height


def test_finetune_task_ratio_keeps_exact_share_chosen_by_seed(sources):
    t = frame_table(sources["a"])
    instr = sorted(t["instruction"].unique().to_list())[0]
    n_eps = t.filter(pl.col("instruction") == instr)["episode_id"].n_unique()

    def kept(seed: int, r: float) -> set:
        ds = FinetuneDataset({"a": sources["a"]}, image_size=8, chunk=2, seed=seed, heldout_fraction=0.0,
                             task_ratio={instr: r}, instructions=[instr])
        steps = Counter(i["actions"][0].numpy().round(6).tobytes() for i in ds)
        return set(steps)

    full = kept(0, 1.0)
    assert kept(0, 0.0) == set()
    half0, half1 = kept(0, 0.5), kept(1, 0.5)
    assert half0 == kept(0, 0.5) and half0 <= full
    rows_per_ep = t.filter(pl.col("instruction") == instr).group_by("episode_id").len()
    ds = FinetuneDataset({"a": sources["a"]}, image_size=8, chunk=2, seed=0, heldout_fraction=0.0,
                         task_ratio={instr: 0.5})
    assert len(ds.dropped) == n_eps - round(0.5 * n_eps)
    assert half0 != half1 or n_eps <= 1
    assert rows_per_ep.height == n_eps


def test_decode_cache_gives_the_same_stream_decodes_once_and_keeps_its_budget(sources, monkeypatch):
    import lada.data.frames as F

    calls = []
    real = F.decode_resize
    monkeypatch.setattr(F, "decode_resize", lambda data, size: calls.append(1) or real(data, size))

    def epochs(ds, n):
        out = []
        for e in range(n):
            ds.set_epoch(e)
            out.append([(it["instruction"], it["image"].clone(), it["actions"]) for it in ds])
        return out

    mk = lambda mb: FinetuneDataset(sources, image_size=16, chunk=4, seed=1, shuffle_buffer=8,  # noqa: E731
                                    heldout_fraction=0.2, decode_cache_mb=mb)
    plain = epochs(mk(0), 2)
    n_plain = len(calls)
    calls.clear()
    cached_ds = mk(64)
    cached = epochs(cached_ds, 2)
    assert len(calls) == len(plain[0]) and n_plain == 2 * len(plain[0])   # decoded once, not per epoch
    for a, b in zip(plain, cached):
        assert len(a) == len(b) > 0
        for (ia, xa, aa), (ib, xb, ab) in zip(a, b):
            assert ia == ib and torch.equal(xa, xb) and torch.equal(aa, ab)
    # a budget smaller than the data caches what fits and no more; the stream is still the same
    small = mk(16 * 16 * 3 * 5 / 2 ** 20 + 0.02)
    assert [torch.equal(x, y[1]) for x, y in zip([i["image"] for i in small], plain[0])] == [True] * len(plain[0])
    assert 0 < len(small._decoded) < len(plain[0]) and small._cached_bytes <= small.decode_cache_bytes
    with pytest.raises(ValueError, match="decode_cache_mb"):
        mk(-1)


@pytest.mark.parametrize("mode,fmt", [("RGB", "JPEG"), ("L", "JPEG"), ("CMYK", "JPEG"), ("RGB", "PNG")])
def test_decode_resize_gives_pils_pixels_for_every_format(mode, fmt):
    """The torchvision fast path for RGB JPEG must give the pixels PIL gives (it feeds training,
    and the evaluation frames are never JPEG-decoded); other formats take PIL's path."""
    import io

    from PIL import Image

    from lada.data.frames import decode_resize

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:96, 0:96]
    rgb = np.stack([xx * 2, yy * 2, (xx + yy) % 256], -1).astype(np.uint8)
    rgb = np.clip(rgb.astype(int) + rng.integers(-20, 20, rgb.shape), 0, 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgb).convert(mode).save(buf, format=fmt)
    data = buf.getvalue()
    for size in (96, 64):
        with Image.open(io.BytesIO(data)) as im:
            im = im.convert("RGB")
            expected = np.asarray(im if im.size == (size, size) else im.resize((size, size), Image.BILINEAR))
        got = decode_resize(data, size)
        assert got.dtype == torch.uint8 and tuple(got.shape) == (size, size, 3)
        np.testing.assert_array_equal(got.numpy(), expected)
    with pytest.raises(Exception):
        decode_resize(b"\xff\xd8 not a jpeg", 64)


def test_instruction_ratios_let_the_more_specific_rule_win():
    """FinetuneConfig.instruction_ratios, the table the dataset samples by: a uniform task_ratio,
    then a source's ratio, then a named instruction's, then an exclusion (0); all at 1: None."""
    from lada.train import FinetuneConfig
    frames = {"a": ["a1", "a2"], "b": ["b1"]}
    of = lambda srcs: [i for name in srcs for i in frames[name]]      # noqa: E731
    cfg = lambda **kw: FinetuneConfig(sources={"a": "A", "b": "B"}, **kw)   # noqa: E731
    assert cfg().instruction_ratios(of) is None
    assert cfg(task_ratio=0.5).instruction_ratios(of) == {"a1": 0.5, "a2": 0.5, "b1": 0.5}
    assert cfg(task_ratio=0.5, source_ratio={"a": 0.2}).instruction_ratios(of) == {"a1": 0.2, "a2": 0.2, "b1": 0.5}
    got = cfg(task_ratio={"a2": 1.0}, source_ratio={"a": 0.2}, exclude_instructions=["b1"]).instruction_ratios(of)
    assert got == {"a1": 0.2, "a2": 1.0, "b1": 0.0}
    assert cfg(task_ratio={}).instruction_ratios(of) == {}


def test_source_ratio_scales_a_sources_other_instructions_and_exclusions_drop_theirs(sources):
    """The generalization study's data ratio (FinetuneConfig.source_ratio): each instruction of the
    named source that task_ratio does not name keeps round(r * n) of its episodes; task_ratio's own
    entries and exclude_instructions (ratio 0) win over it."""
    from lada.train.config import FinetuneConfig
    from lada.train.distributed import DistInfo
    from lada.train.finetuning import build_datasets
    t = frame_table(sources["a"])
    instrs = sorted(t["instruction"].unique().to_list())
    eps = {i: t.filter(pl.col("instruction") == i)["episode_id"].n_unique() for i in instrs}
    assert len(instrs) >= 2

    def dropped(**kw) -> dict[str, int]:
        cfg = FinetuneConfig(sources={"a": sources["a"]}, heldout_fraction=0.0, steps=1, **kw)
        train, _ = build_datasets(cfg, 8, DistInfo(rank=0, world_size=1, local_rank=0, device="cpu"))
        firsts = t.filter(pl.col("step") == 0)
        return {i: int(firsts.filter((pl.col("instruction") == i) & pl.col("episode_id").is_in(list(train.dropped))).height)
                for i in instrs}

    assert dropped(source_ratio={"a": 0.5}) == {i: n - round(0.5 * n) for i, n in eps.items()}
    assert dropped(source_ratio={"a": 0.0}, task_ratio={instrs[0]: 1.0}) == {instrs[0]: 0, **{i: eps[i] for i in instrs[1:]}}
    got = dropped(source_ratio={"a": 1.0}, exclude_instructions=[instrs[1]])
    assert got[instrs[1]] == eps[instrs[1]] and got[instrs[0]] == 0
    with pytest.raises(ValueError, match="source_ratio must map names of sources"):
        FinetuneConfig(sources={"a": sources["a"]}, source_ratio={"b": 0.5})
