"""The image feature cache of a frozen trunk (``lada features``; read by the training datasets).

With ``model.freeze: towers`` the image trunk's output is a pure function of (trunk weights, model
image size, frame bytes), so it is computed once per distinct frame instead of at every step of
every training run. A cache directory holds:

* ``features.parquet``: ``key`` binary(16) = blake2b of the encoded frame bytes (the frames' own
  ``image`` column, so a re-encoded or re-rendered frame gets a new key), ``feature``
  fixed_size_list<float32>[F], one row per distinct frame, in first-seen order. The non-null
  ``wrist_image`` frames are cached in the same table under the same key scheme (the wrist camera
  goes through the same frozen trunk: lada.model.LadaModel.wrist_features), so one lookup serves
  both cameras; frames without a wrist camera add nothing;
* ``meta.json``: what the features are a function of (``clip_model``, the towers' weight sha256s,
  ``image_size``, ``feature_dim``) and counts. :class:`FeatureCache` refuses a cache whose
  meta does not match the model it is asked to serve, naming the file and the key that differs.

Augmentation changes pixels, so it cannot be applied to cached features: a config with both is
refused (``lada.train.config``). The default profile trains without augmentation.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from lada.fileio import atomic_write_json

FEATURES_FILE, META_FILE = "features.parquet", "meta.json"


def image_key(data: bytes) -> bytes:
    """The cache key of one encoded frame: 16 bytes of blake2b over its bytes."""
    return hashlib.blake2b(data, digest_size=16).digest()


def model_signature(model: Any) -> dict[str, Any]:
    """What a cached feature is a function of, for ``model`` (a LadaModel with a frozen image trunk)."""
    from lada.towers import describe
    d = describe(model.cfg.clip_model, model.cfg.pretrained)
    return {"clip_model": model.cfg.clip_model, "image_weights": (d.get("image") or {}).get("sha256"),
            "pretrained": model.cfg.pretrained, "image_size": int(model.image_size),
            "image_pool": model.cfg.image_pool, "feature_dim": int(model.trunk_feature_dim)}


def compute_features(frames_dir: str | Path, model: Any, out_dir: str | Path, batch_size: int = 8,
                     progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Trunk features of every distinct frame under ``frames_dir`` (its ``part-*.parquet``: the
    ``image`` column and the non-null ``wrist_image`` frames) -> ``out_dir/features.parquet`` +
    ``meta.json``, written atomically; returns the meta (``frames``: agentview frames read,
    ``wrist_frames``: wrist frames read, ``distinct_frames``: rows cached).

    A frame that cannot be decoded raises ``ValueError`` naming the file, episode and step, before
    anything is written. ``progress(n)`` is called with the frames done after each batch.

    The trunk runs as the graph every evaluation query runs (lada.inference.trunk_graph; the meta's
    ``graph`` says which ran), 8 frames a forward: 64 ran slower per frame (the activations of a
    batch that size leave the cache)."""
    from lada.data.frames import decode_resize, part_files
    from lada.inference import GRAPH, trunk_graph
    if "image" not in model.frozen_trunks():
        raise ValueError("lada features needs a frozen image trunk: model.freeze must be 'towers'")
    model.eval()
    graph = trunk_graph(model)
    # the graph's output, flattened as LadaModel.trunk_image_features flattens the eager trunk's
    trunk = (lambda x: graph(x).flatten(1)) if graph is not None else model.trunk_image_features
    t0 = time.perf_counter()
    keys: list[bytes] = []
    seen: set[bytes] = set()
    feats: list[np.ndarray] = []
    frames = wrist_frames = 0
    pending: list[torch.Tensor] = []

    def flush() -> None:
        if pending:
            x = model.preprocess(torch.stack(pending))
            with torch.no_grad():
                feats.append(trunk(x).float().numpy())
            pending.clear()
            if progress is not None:
                progress(frames + wrist_frames)

    for f in part_files(frames_dir):
        names = pq.ParquetFile(f).schema_arrow.names
        cols = [c for c in ("image", "wrist_image") if c in names]
        t = pq.read_table(f, columns=["episode_id", "step", *cols])
        # the agentview frames first, then the file's wrist frames: without a wrist camera the
        # table and its batches are what they were before wrist frames were cached
        for col in cols:
            for i, data in enumerate(t.column(col).to_pylist()):
                if data is None and col == "wrist_image":      # a frame without a wrist camera
                    continue
                if col == "image":
                    frames += 1
                else:
                    wrist_frames += 1
                k = image_key(data)
                if k in seen:
                    continue
                try:
                    img = decode_resize(data, model.image_size)
                except Exception as e:   # PIL raises several types for bad bytes
                    raise ValueError(f"{f}: episode {t.column('episode_id')[i].as_py()!r} step "
                                     f"{t.column('step')[i].as_py()}: {col} does not decode ({e})") from e
                seen.add(k)
                keys.append(k)
                pending.append(img)
                if len(pending) == batch_size:
                    flush()
    flush()
    arr = np.concatenate(feats) if feats else np.zeros((0, model.trunk_feature_dim), np.float32)
    meta = {**model_signature(model), "graph": GRAPH if graph is not None else "eager", "frames": frames, "wrist_frames": wrist_frames, "distinct_frames": len(keys),
            "seconds": round(time.perf_counter() - t0, 2), "source": str(frames_dir)}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = pa.table({"key": pa.array(keys, pa.binary(16)),
                      "feature": pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1), pa.float32()),
                                                                   arr.shape[1])})
    tmp = out / f".{FEATURES_FILE}.tmp"
    pq.write_table(table, tmp, compression="zstd")
    os.replace(tmp, out / FEATURES_FILE)
    atomic_write_json(out / META_FILE, meta, sort_keys=False)
    return meta


class FeatureCache:
    """Cached trunk features of one or more cache directories, looked up by frame bytes (an
    agentview or a wrist frame: one table holds both).

    ``get(data)`` -> float32 (F,) tensor; a frame missing from every cache is a ``KeyError``
    naming the caches (the cache was built from other frames than the training reads)."""

    def __init__(self, dirs: dict[str, str | Path], expect: dict[str, Any] | None = None) -> None:
        if not dirs:
            raise ValueError("FeatureCache needs at least one cache directory")
        self.dirs = {n: Path(d) for n, d in dirs.items()}
        index: dict[bytes, int] = {}
        blocks, rows = [], 0
        dim = None
        for name, d in sorted(self.dirs.items()):
            meta_f, feat_f = d / META_FILE, d / FEATURES_FILE
            if not meta_f.is_file() or not feat_f.is_file():
                raise FileNotFoundError(f"feature cache {name!r}: no {META_FILE} / {FEATURES_FILE} in {d} "
                                        f"(run `lada features`)")
            meta = json.loads(meta_f.read_text())
            for k, v in (expect or {}).items():
                if meta.get(k) != v:
                    raise ValueError(f"{meta_f}: feature cache made with {k}={meta.get(k)!r}, the model has "
                                     f"{v!r}: rebuild it (`lada features`)")
            t = pq.read_table(feat_f)
            f = t.column("feature").combine_chunks()
            width = f.type.list_size
            if dim is not None and width != dim:
                raise ValueError(f"{feat_f}: features of width {width}, other caches have {dim}")
            dim = width
            block = np.asarray(f.flatten(), dtype=np.float32).reshape(-1, width)
            for j, k in enumerate(t.column("key").to_pylist()):
                index.setdefault(k, rows + j)
            blocks.append(block)
            rows += len(block)
        self.features = torch.from_numpy(np.concatenate(blocks))       # (N, F)
        self.index = index
        self.dim = int(dim or 0)

    def get(self, data: bytes) -> torch.Tensor:                        # encoded frame -> (F,)
        row = self.index.get(image_key(data))
        if row is None:
            raise KeyError(f"frame not in the feature cache {sorted(str(d) for d in self.dirs.values())}: "
                           f"rebuild it from the frames the training reads (`lada features`)")
        return self.features[row]

    def __len__(self) -> int:
        return len(self.index)
