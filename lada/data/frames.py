"""Parquet frames (one row per step) and the torch datasets that stream them to training.

``FRAMES_SCHEMA`` is what `lada ingest` writes; `lada label` appends ``LABEL_FIELDS``. Every row
group holds whole episodes (rows in step order), so a loader reading one row group sees each
episode's neighbouring steps: the previous gripper of :class:`PretrainDataset` and the next-K
action chunk of :class:`FinetuneDataset` are computed inside a row group.

Both datasets are ``IterableDataset``s that split row groups over DataLoader workers and DDP
ranks (``rank/world_size``), shuffle through a bounded buffer of undecoded rows, decode images
in the worker, and are deterministic for a (seed, epoch, world size, workers). The held-out split
is by episode: ``hash(episode_id) < heldout_fraction`` (blake2b, independent of the seed).

``decode_cache_mb`` keeps decoded images, keyed by their encoded bytes, up to that many MiB (no
eviction; 0 = off): a small dataset read for many epochs is decoded once instead of every epoch
(JPEG decode + resize was 16 s of a 95-s, 600-step fine-tune on the 2-core machine). A cached
image is the decode of the same bytes, so the stream is identical with or without the cache. The
cache lives in the process that iterates: the main process with ``num_workers=0``; DataLoader
workers are re-created every epoch and start empty.
"""

from __future__ import annotations

import hashlib
import io
import itertools
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import torch
from torch.utils.data import IterableDataset, get_worker_info

from lada.data.schema import FRAMES_SCHEMA, LABEL_FIELDS, LABELLED_SCHEMA  # noqa: E402,F401  (re-exported)

SPLITS = ("train", "heldout")


def part_files(directory: str | Path) -> list[Path]:
    """The sorted ``part-*.parquet`` files of a frames directory (error naming it if none)."""
    files = sorted(Path(directory).glob("part-*.parquet"))
    if not files:
        raise FileNotFoundError(f"{directory}: no part-*.parquet files (run `lada ingest` / `lada label`)")
    return files


def heldout_mask(episode_ids: np.ndarray | list[str], fraction: float) -> np.ndarray:
    """(N,) bool: True where the episode belongs to the held-out split (hash < fraction)."""
    ids = np.asarray(episode_ids, dtype=object)
    uniq, inv = np.unique(ids, return_inverse=True)
    h = np.array([int.from_bytes(hashlib.blake2b(str(u).encode(), digest_size=8).digest(), "little")
                  for u in uniq], dtype=np.float64) / 2.0 ** 64
    return (h < fraction)[inv]


def decode_resize(data: bytes, size: int) -> torch.Tensor:
    """Encoded image bytes -> (size, size, 3) uint8 tensor.

    A 3-channel JPEG is decoded by torchvision's libjpeg-turbo binding: the same pixels as PIL's
    decoder (all 9043 default-profile frames checked equal, at 64² and 128²) at 0.26 instead of 0.46 ms a 128²
    frame, because PIL parses the JPEG markers in Python. Anything else (PNG, grayscale or CMYK
    JPEG, undecodable bytes) and the resize go through PIL, as before."""
    from PIL import Image

    if data[:2] == b"\xff\xd8":
        from torchvision.io import decode_jpeg

        try:
            chw = decode_jpeg(torch.frombuffer(bytearray(data), dtype=torch.uint8))
        except RuntimeError:
            chw = None                       # let PIL decode it or raise its own error
        if chw is not None and chw.shape[0] == 3:
            hwc = chw.permute(1, 2, 0)
            if tuple(hwc.shape[:2]) == (size, size):
                return hwc.contiguous()
            resized = Image.fromarray(hwc.numpy()).resize((size, size), Image.BILINEAR)
            return torch.from_numpy(np.asarray(resized).copy())
    with Image.open(io.BytesIO(data)) as im:
        im = im.convert("RGB")
        if im.size != (size, size):
            im = im.resize((size, size), Image.BILINEAR)
        return torch.from_numpy(np.asarray(im).copy())


def prev_gripper(action: np.ndarray, step: np.ndarray) -> np.ndarray:
    """(N, 7) canonical actions, (N,) step index, rows in step order per episode -> (N,) the
    previous step's gripper command (the current one at an episode's first step)."""
    prev = np.empty(len(action), dtype=np.float32)
    prev[1:] = action[:-1, 6]
    if len(action):
        prev[0] = action[0, 6]
    return np.where(step == 0, action[:, 6], prev).astype(np.float32)


def collate(batch: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack tensors to (B, ...), keep strings as lists."""
    if not batch:
        raise ValueError("cannot collate an empty batch")
    out: dict[str, Any] = {}
    for k, v in batch[0].items():
        vals = [b[k] for b in batch]
        out[k] = torch.stack(vals) if isinstance(v, torch.Tensor) else vals
    return out


class _FrameStream(IterableDataset):
    """Shared machinery: row-group assignment, split filter, bounded shuffle buffer."""

    columns: tuple[str, ...] = ()

    def __init__(self, sources: dict[str, str], image_size: int, seed: int, split: str,
                 heldout_fraction: float, shuffle_buffer: int, rank: int, world_size: int,
                 decode_cache_mb: float = 0.0, features: Any = None) -> None:
        super().__init__()
        self.features = features        # a lada.data.features.FeatureCache: items carry trunk features
        if not sources:
            raise ValueError("sources must name at least one frames directory")
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if not 0.0 <= heldout_fraction < 1.0:
            raise ValueError(f"heldout_fraction must be in [0, 1), got {heldout_fraction}")
        if image_size <= 0 or shuffle_buffer < 1 or not 0 <= rank < world_size:
            raise ValueError(f"bad image_size/shuffle_buffer/rank: {image_size}, {shuffle_buffer}, "
                             f"{rank}/{world_size}")
        self.sources, self.image_size, self.seed, self.split = dict(sources), image_size, seed, split
        self.heldout_fraction, self.shuffle_buffer = heldout_fraction, shuffle_buffer
        self.rank, self.world_size, self.epoch = rank, world_size, 0
        if decode_cache_mb < 0:
            raise ValueError(f"decode_cache_mb must be >= 0, got {decode_cache_mb}")
        self.decode_cache_bytes = int(decode_cache_mb * 2 ** 20)
        self._decoded: dict[bytes, torch.Tensor] = {}
        self._cached_bytes = 0
        self.units: dict[str, list[tuple]] = {}
        for name, d in self.sources.items():
            units = []
            for f in part_files(d):
                pf = pq.ParquetFile(f)
                meta = pf.metadata
                missing = set(self.columns) - set(pf.schema_arrow.names)
                if missing:
                    raise ValueError(f"{f}: missing columns {sorted(missing)} (source {name!r}; "
                                     f"labelled frames from `lada label` are needed)")
                units += [(name, str(f), i, meta.row_group(i).num_rows) for i in range(meta.num_row_groups)]
            self.units[name] = units

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    # -- worker share
    def _worker(self) -> tuple[int, int]:
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        return self.rank * nw + wid, self.world_size * nw

    def _my_units(self, name: str, gid: int, total: int, cycle: int = 0
                  ) -> list[tuple[tuple, int, int]]:
        """This worker's (unit, row stride offset, stride) list for one source. The order comes
        from (seed, epoch, source, cycle) only, so all workers agree on it and take disjoint
        shares. With fewer row groups than workers every worker reads them all and keeps every
        ``total``-th row, so no worker is left without data."""
        units = self.units[name]
        tag = int.from_bytes(hashlib.blake2b(name.encode(), digest_size=4).digest(), "little")
        order = np.random.default_rng([self.seed, self.epoch, tag, cycle]).permutation(len(units))
        if len(units) >= total:
            return [(units[i], 0, 1) for i in order[gid::total]]
        return [(units[i], gid, total) for i in order]

    def _rows(self, unit: tuple, offset: int, stride: int) -> list[dict]:
        name, file, rg, _ = unit
        table = pq.ParquetFile(file).read_row_group(rg, columns=list(self.columns))
        keep = heldout_mask(table.column("episode_id").to_numpy(zero_copy_only=False),
                            self.heldout_fraction)
        if self.split == "train":
            keep = ~keep
        keep &= self._filter(name, table)
        rows = self._records(name, table, keep)
        return rows[offset::stride] if stride > 1 else rows

    def _filter(self, name: str, table: pa.Table) -> np.ndarray:
        return np.ones(table.num_rows, dtype=bool)

    def has_rows(self) -> bool:
        """Whether this split holds any row (reads the episode and instruction columns only): an
        empty held-out split is found before training, not at its first evaluation."""
        cols = [c for c in ("episode_id", "instruction") if c in self.columns]
        for name, units in self.units.items():
            for _, file, rg, _n in units:
                table = pq.ParquetFile(file).read_row_group(rg, columns=cols)
                keep = heldout_mask(table.column("episode_id").to_numpy(zero_copy_only=False), self.heldout_fraction)
                if self.split == "train":
                    keep = ~keep
                if (keep & self._filter(name, table)).any():
                    return True
        return False

    def _records(self, name: str, table: pa.Table, keep: np.ndarray) -> list[dict]:
        raise NotImplementedError

    def _finish(self, rec: dict) -> dict:
        rec = dict(rec)
        # cached trunk features (F,) float32 in place of the frame: the same function of the frame
        # as the live trunk (lada.data.features), so the stream's order and content are unchanged
        for key in ("image", "wrist_image") if "wrist_image" in rec else ("image",):
            rec[key] = self.features.get(rec[key]) if self.features is not None else self._decode(rec[key])
        return rec

    def _decode(self, data: bytes) -> torch.Tensor:
        """(size, size, 3) uint8 for encoded ``data``, from the decode cache when it is there."""
        if not self.decode_cache_bytes:
            return decode_resize(data, self.image_size)
        img = self._decoded.get(data)
        if img is None:
            img = decode_resize(data, self.image_size)
            cost = img.nbytes + len(data)
            if self._cached_bytes + cost <= self.decode_cache_bytes:
                self._decoded[data] = img
                self._cached_bytes += cost
        return img

    def _stream(self, rng: np.random.Generator, gid: int, total: int) -> Iterator[dict]:
        raise NotImplementedError

    def __iter__(self) -> Iterator[dict]:
        gid, total = self._worker()
        rng = np.random.default_rng([self.seed, self.epoch, gid, total])
        buf: list[dict] = []
        for rec in self._stream(rng, gid, total):
            if len(buf) < self.shuffle_buffer:
                buf.append(rec)
                continue
            j = int(rng.integers(len(buf)))
            out, buf[j] = buf[j], rec
            yield self._finish(out)
        for j in rng.permutation(len(buf)):
            yield self._finish(buf[j])

    def _source_stream(self, name: str, gid: int, total: int, cycle: bool) -> Iterator[dict]:
        for n in itertools.count():
            got = False
            for unit, off, stride in self._my_units(name, gid, total, n):
                rows = self._rows(unit, off, stride)
                got = got or bool(rows)
                yield from rows
            if not cycle or not got:
                return


class PretrainDataset(_FrameStream):
    """Labelled frames of a weighted mixture for pretraining.

    Yields dicts: ``image`` uint8 (S, S, 3) (with ``features``: the cached trunk feature float32
    (F,)), ``instruction`` / ``description`` str,
    ``translation`` / ``rotation`` / ``gripper`` int64 scalars, ``action`` float32 (7,) canonical,
    ``prev_gripper`` float32 scalar (previous step's canonical gripper, the current one at step 0).

    With ``weights`` (train split) each draw picks a source with probability ∝ weight (sources
    that run out restart in a new order) and an epoch has as many draws as this worker's share of
    rows; without weights (or on the held-out split) every row comes once per epoch.
    """

    columns = ("episode_id", "step", "image", "instruction", "description", "translation",
               "rotation", "gripper", "action")

    def __init__(self, sources: dict[str, str], weights: dict[str, float] | None = None,
                 image_size: int = 128, seed: int = 0, shuffle_buffer: int = 2048,
                 split: str = "train", heldout_fraction: float = 0.05, rank: int = 0,
                 world_size: int = 1, decode_cache_mb: float = 0.0, features: Any = None) -> None:
        super().__init__(sources, image_size, seed, split, heldout_fraction, shuffle_buffer,
                         rank, world_size, decode_cache_mb, features)
        if weights is not None:
            unknown = set(weights) - set(self.sources)
            missing = set(self.sources) - set(weights)
            if unknown or missing:
                raise ValueError(f"weights must name exactly the sources; unknown {sorted(unknown)}, "
                                 f"missing {sorted(missing)}")
            if any(w < 0 for w in weights.values()) or sum(weights.values()) <= 0:
                raise ValueError(f"weights must be >= 0 with a positive sum, got {weights}")
        self.weights = dict(weights) if weights is not None else None

    def _records(self, name: str, table: pa.Table, keep: np.ndarray) -> list[dict]:
        action = np.asarray(table.column("action").combine_chunks().flatten(), dtype=np.float32).reshape(-1, 7)
        prev = prev_gripper(action, table.column("step").to_numpy())
        idx = np.flatnonzero(keep)
        cols = {c: table.column(c).to_numpy(zero_copy_only=False)[idx]
                for c in ("image", "instruction", "description")}
        ids = {c: table.column(c).to_numpy().astype(np.int64)[idx] for c in ("translation", "rotation", "gripper")}
        act, pg = action[idx], prev[idx]
        return [{"image": cols["image"][k], "instruction": cols["instruction"][k],
                 "description": cols["description"][k],
                 "translation": torch.tensor(ids["translation"][k]),
                 "rotation": torch.tensor(ids["rotation"][k]),
                 "gripper": torch.tensor(ids["gripper"][k]),
                 "action": torch.from_numpy(act[k].copy()), "prev_gripper": torch.tensor(pg[k])}
                for k in range(len(idx))]

    def _stream(self, rng: np.random.Generator, gid: int, total: int) -> Iterator[dict]:
        names = sorted(self.sources)
        if self.weights is None or self.split == "heldout":
            units = [u for n in names for u in self._my_units(n, gid, total)]
            for j in rng.permutation(len(units)):
                yield from self._rows(*units[j])
            return
        frac = 1.0 - self.heldout_fraction
        # this worker's expected number of rows in the split (row-group metadata, before filters)
        share = int(round(frac * sum(u[3] / stride for n in names
                                     for u, _, stride in self._my_units(n, gid, total))))
        active = [n for n in names if self.weights[n] > 0]
        p = np.array([self.weights[n] for n in active], dtype=np.float64)
        p /= p.sum()
        streams = {n: self._source_stream(n, gid, total, cycle=True) for n in active}
        for _ in range(share):
            if not streams:
                return
            k = int(rng.choice(len(active), p=p))
            rec = next(streams[active[k]], None)
            if rec is None:                      # a source with no rows in this split: drop it
                streams.pop(active[k])
                keep = [i for i, n in enumerate(active) if n in streams]
                active = [active[i] for i in keep]
                p = p[keep] / p[keep].sum() if keep else p[:0]
                continue
            yield rec


class FinetuneDataset(_FrameStream):
    """Frames with their next ``chunk`` actions for fine-tuning.

    Yields ``image`` uint8 (S, S, 3) (or its cached trunk feature (F,)), ``instruction`` str, ``actions`` float32 (K, 7) canonical
    (this step's action and the next K-1; past the episode's end the last action repeats and
    ``mask`` bool (K,) is False). ``task_ratio`` keeps round(r·n) of an instruction's n training
    episodes, chosen by ``seed``; ``instructions`` keeps only those instructions.

    ``inputs`` (the model's ``ModelConfig.inputs``) adds the recorded columns it names:
    ``wrist_image`` uint8 (S, S, 3) (or its cached feature (F,)) and ``state`` float32 (D,) raw
    (standardised at collation with :meth:`state_stats`, lada.train.finetuning). A kept row whose
    column is null, or whose state has another length than ``state_dim``, is a ValueError naming
    the source folder, episode and step.
    """

    columns = ("episode_id", "step", "is_last", "image", "instruction", "action")

    def __init__(self, sources: dict[str, str], image_size: int = 128, chunk: int = 8, seed: int = 0,
                 split: str = "train", heldout_fraction: float = 0.05,
                 task_ratio: dict[str, float] | None = None, instructions: list[str] | None = None,
                 shuffle_buffer: int = 2048, rank: int = 0, world_size: int = 1,
                 decode_cache_mb: float = 0.0, features: Any = None,
                 inputs: tuple[str, ...] = ("image",), state_dim: int = 8) -> None:
        extra = tuple(c for c in ("wrist_image", "state") if c in inputs)
        unknown = set(inputs) - {"image", *extra}
        if unknown or "image" not in inputs:
            raise ValueError(f"inputs must be 'image' and any of wrist_image, state; got {list(inputs)}")
        self.inputs, self.state_dim = ("image", *extra), int(state_dim)
        if extra:                                   # read with the row groups (checked for by _FrameStream)
            self.columns = type(self).columns + extra
        super().__init__(sources, image_size, seed, split, heldout_fraction, shuffle_buffer,
                         rank, world_size, decode_cache_mb, features)
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        for instr, r in (task_ratio or {}).items():
            if not 0.0 <= r <= 1.0:
                raise ValueError(f"task_ratio[{instr!r}] must be in [0, 1], got {r}")
        self.chunk, self.task_ratio = chunk, dict(task_ratio or {})
        self.instructions = set(instructions) if instructions is not None else None
        self.dropped = self._dropped_episodes() if self.task_ratio and split == "train" else set()

    def _dropped_episodes(self) -> set[str]:
        """Training episodes removed by ``task_ratio`` (exact counts, seeded choice)."""
        per_task: dict[str, set[str]] = {}
        for name, d in sorted(self.sources.items()):
            for f in part_files(d):
                t = pq.read_table(f, columns=["episode_id", "instruction", "step"])
                first = t.filter(pc.equal(t.column("step"), 0))
                eids = first.column("episode_id").to_numpy(zero_copy_only=False)
                instr = first.column("instruction").to_numpy(zero_copy_only=False)
                train = ~heldout_mask(eids, self.heldout_fraction) if len(eids) else np.zeros(0, bool)
                for e, i in zip(eids[train], instr[train]):
                    if i in self.task_ratio:
                        per_task.setdefault(i, set()).add(e)
        dropped: set[str] = set()
        for instr in sorted(per_task):
            eps = sorted(per_task[instr])
            rng = np.random.default_rng([self.seed, *hashlib.blake2b(instr.encode(), digest_size=4).digest()])
            keep = int(round(self.task_ratio[instr] * len(eps)))
            dropped.update(eps[i] for i in rng.permutation(len(eps))[keep:])
        return dropped

    def _filter(self, name: str, table: pa.Table) -> np.ndarray:
        keep = np.ones(table.num_rows, dtype=bool)
        if self.instructions is not None:
            instr = table.column("instruction").to_numpy(zero_copy_only=False)
            keep &= np.isin(instr, list(self.instructions))
        if self.dropped:
            eids = table.column("episode_id").to_numpy(zero_copy_only=False)
            keep &= ~np.isin(eids, list(self.dropped))
        return keep

    def _records(self, name: str, table: pa.Table, keep: np.ndarray) -> list[dict]:
        n = table.num_rows
        action = np.asarray(table.column("action").combine_chunks().flatten(), dtype=np.float32).reshape(n, 7)
        is_last = table.column("is_last").to_numpy(zero_copy_only=False).astype(bool)
        # index of each row's episode end: the next is_last at or after it
        last_pos = np.flatnonzero(is_last)
        end = last_pos[np.minimum(np.searchsorted(last_pos, np.arange(n)), len(last_pos) - 1)] \
            if len(last_pos) else np.full(n, n - 1)
        end = np.where(end < np.arange(n), n - 1, end)
        want = np.arange(n)[:, None] + np.arange(self.chunk)[None, :]
        mask = want <= end[:, None]
        chunks = action[np.minimum(want, end[:, None])]              # (n, K, 7)
        idx = np.flatnonzero(keep)
        images = table.column("image").to_numpy(zero_copy_only=False)
        instr = table.column("instruction").to_numpy(zero_copy_only=False)
        prev = prev_gripper(action, table.column("step").to_numpy())
        rows = [{"image": images[k], "instruction": instr[k],
                 "actions": torch.from_numpy(chunks[k].copy()), "mask": torch.from_numpy(mask[k].copy()),
                 "prev_gripper": torch.tensor(prev[k])}
                for k in idx]
        if "wrist_image" in self.inputs:
            self._require(name, table, idx, "wrist_image")
            wrist = table.column("wrist_image").to_numpy(zero_copy_only=False)[idx]
            for r, w in zip(rows, wrist):
                r["wrist_image"] = w
        if "state" in self.inputs:
            state = self._states(name, table, idx)                          # (len(idx), D)
            for r, st in zip(rows, state):
                r["state"] = torch.from_numpy(st.copy())
        return rows

    def _require(self, name: str, table: pa.Table, idx: np.ndarray, column: str) -> None:
        """ValueError naming the first of rows ``idx`` whose ``column`` is null."""
        null = table.column(column).is_null().to_numpy(zero_copy_only=False)[idx]
        if null.any():
            k = idx[int(np.argmax(null))]
            raise ValueError(f"{self.sources[name]}: episode {table.column('episode_id')[k].as_py()!r} step "
                             f"{table.column('step')[k].as_py()}: no {column} (null), and the model reads it "
                             f"(model.inputs {list(self.inputs)}): record the frames with it "
                             f"(`lada demos --wrist` for wrist_image) or leave it out of model.inputs")

    def _states(self, name: str, table: pa.Table, idx: np.ndarray) -> np.ndarray:
        """Rows ``idx`` of the ``state`` column -> (len(idx), state_dim) float32; null or
        wrong-length rows raise, naming the episode and step."""
        self._require(name, table, idx, "state")
        col = table.column("state").combine_chunks()
        offsets = np.asarray(col.offsets)                                   # (n + 1,) into col.values
        length = (offsets[1:] - offsets[:-1])[idx]
        if (length != self.state_dim).any():
            k = idx[int(np.argmax(length != self.state_dim))]
            raise ValueError(f"{self.sources[name]}: episode {table.column('episode_id')[k].as_py()!r} step "
                             f"{table.column('step')[k].as_py()}: state has {int(offsets[k + 1] - offsets[k])} "
                             f"entries, the model reads {self.state_dim} (model.state_dim)")
        values = np.asarray(col.values, dtype=np.float32)
        return values[offsets[idx][:, None] + np.arange(self.state_dim)[None, :]]

    def state_stats(self) -> dict[str, list[float]]:
        """{"mean", "std"} (D floats each) of the state over every row of this split (all ranks'
        rows, so every rank standardises alike), after ``task_ratio`` and ``instructions``."""
        if "state" not in self.inputs:
            raise ValueError("state_stats: this dataset does not read the state (inputs without 'state')")
        parts = []
        for name, units in sorted(self.units.items()):
            for _, file, rg, _n in units:
                table = pq.ParquetFile(file).read_row_group(rg, columns=["episode_id", "step", "instruction", "state"])
                keep = heldout_mask(table.column("episode_id").to_numpy(zero_copy_only=False), self.heldout_fraction)
                if self.split == "train":
                    keep = ~keep
                idx = np.flatnonzero(keep & self._filter(name, table))
                if len(idx):
                    parts.append(self._states(name, table, idx))
        if not parts:
            raise ValueError(f"state_stats: the {self.split} split of {sorted(self.sources)} has no rows")
        return compute_state_stats(np.concatenate(parts))

    def _stream(self, rng: np.random.Generator, gid: int, total: int) -> Iterator[dict]:
        units = [u for n in sorted(self.sources) for u in self._my_units(n, gid, total)]
        for j in rng.permutation(len(units)):
            yield from self._rows(*units[j])


def compute_state_stats(states: np.ndarray) -> dict[str, list[float]]:
    """(N, D) robot states of the training split -> {"mean", "std": D floats each}: what a
    checkpoint stores as ``state_stats`` and :class:`StateNormalizer` applies."""
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 2 or len(s) == 0:
        raise ValueError(f"state statistics need (N, D) states with N > 0, got shape {s.shape}")
    if not np.isfinite(s).all():
        raise ValueError("state statistics: the training states hold non-finite values")
    return {"mean": s.mean(0).tolist(), "std": s.std(0).tolist()}
