"""RLDS datasets in the TFDS on-disk layout, read and written without TensorFlow.

Layout: ``<out_dir>/<name>/<version>/{dataset_info.json, features.json,
<name>-train.tfrecord-NNNNN-of-MMMMM}``. Each record is one ``tf.train.Example`` holding a whole
episode (its encoding: :mod:`lada.data.rlds_features`; the TFRecord framing:
:mod:`lada.data.tfrecord_io`). This module is the dataset-level API — open/read a version
directory, write one with :class:`RldsWriter` — and re-exports the public names of the other two,
so ``from lada.data.rlds import ...`` is the one import callers need.

Reading streams one record at a time (memory bounded by the largest record). Damage is reported as
:class:`RecordError` (framing/CRC/truncation: file, record index, byte offset) or
:class:`EpisodeError` (a record that is not a usable episode: file, record index, key); with
``on_error="skip"`` both are collected and reading goes on.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from lada.data.rlds_features import (
    DatasetLayoutError, Episode, EpisodeError, FeatureSpec, build_features, decode_example,
    decode_image, encode_example, encode_image, parse_features,
)
from lada.data.tfrecord_io import OnError, RecordError, RldsError, frame_record, iter_records, masked_crc32c
from lada.fileio import atomic_write_json

__all__ = [
    "DatasetDir", "DatasetLayoutError", "Episode", "EpisodeError", "FeatureSpec", "OnError",
    "RecordError", "RldsError", "RldsWriter", "build_features", "decode_example", "decode_image",
    "encode_example", "encode_image", "frame_record", "iter_records", "masked_crc32c",
    "open_dataset", "parse_features", "read_episodes",
]


# ----------------------------------------------------------------------------- dataset directory
@dataclass(frozen=True)
class DatasetDir:
    """A TFDS version directory: its name, version, features and shard files (sorted)."""

    path: Path
    name: str
    version: str
    features: dict[str, FeatureSpec]
    shards: tuple[Path, ...]
    info: dict = field(compare=False, repr=False)


def open_dataset(version_dir: str | os.PathLike, split: str = "train") -> DatasetDir:
    """Validate a TFDS version directory; fails at once naming the path and the missing key."""
    path = Path(version_dir)
    if not path.is_dir():
        raise DatasetLayoutError(f"{path}: not a directory (expected a TFDS version directory "
                                 f"<root>/<dataset>/<version>)")
    for fname in ("dataset_info.json", "features.json"):
        if not (path / fname).is_file():
            raise DatasetLayoutError(f"{path}: missing {fname}: not a TFDS version directory")
    try:
        info = json.loads((path / "dataset_info.json").read_text())
        features = parse_features(json.loads((path / "features.json").read_text()))
    except json.JSONDecodeError as e:
        raise DatasetLayoutError(f"{path}: unreadable JSON metadata: {e}") from e
    name = info.get("name") or path.parent.name
    shards = tuple(sorted(path.glob(f"{name}-{split}.tfrecord-*")))
    if not shards:
        raise DatasetLayoutError(f"{path}: no '{name}-{split}.tfrecord-*' shards")
    if not any(s.in_steps for s in features.values()):
        raise DatasetLayoutError(f"{path / 'features.json'}: no 'steps' sequence feature (not RLDS)")
    return DatasetDir(path, name, str(info.get("version", path.name)), features, shards, info)


# ----------------------------------------------------------------------------- reading
def read_episodes(version_dir: str | os.PathLike, *, decode_images: bool = True,
                  on_error: OnError = "raise", errors: list | None = None,
                  split: str = "train") -> Iterator[Episode]:
    """Stream the episodes of a TFDS version directory, shard by shard, record by record.

    With ``on_error="skip"`` every :class:`RecordError` / :class:`EpisodeError` is appended to
    ``errors`` and the stream goes on (a data-CRC failure skips just that record).
    """
    ds = open_dataset(version_dir, split)
    for shard in ds.shards:
        for index, _, data in iter_records(shard, on_error=on_error, errors=errors):
            try:
                yield decode_example(data, ds.features, file=str(shard), record_index=index,
                                     decode_images=decode_images)
            except EpisodeError as e:
                if on_error == "raise":
                    raise
                if errors is not None:
                    errors.append(e)


# ----------------------------------------------------------------------------- writing
class RldsWriter:
    """Write episodes as a TFDS-layout RLDS dataset; shards appear atomically on :meth:`close`.

    ``ep = {"steps": {"observation": {"image": (T,H,W,3) uint8 | list[bytes] (already encoded),
    "wrist_image": optional, "state": optional (T,S) float32}, "action": (T,A) float32,
    "language_instruction": str | list[str], "is_first"/"is_last"/"is_terminal": optional (T,)
    bool, "reward"/"discount": optional (T,) float32}, "episode_metadata": {"file_path": str}}``.
    """

    def __init__(self, out_dir: str | os.PathLike, dataset_name: str, version: str = "1.0.0",
                 episodes_per_shard: int = 64, image_encoding: str = "jpeg",
                 jpeg_quality: int = 95, description: str = "") -> None:
        if image_encoding not in ("jpeg", "png"):
            raise ValueError(f"image_encoding must be 'jpeg' or 'png', got {image_encoding!r}")
        if episodes_per_shard <= 0:
            raise ValueError(f"episodes_per_shard must be positive, got {episodes_per_shard}")
        self.name, self.version = dataset_name, version
        self.version_dir = Path(out_dir) / dataset_name / version
        self.version_dir.mkdir(parents=True, exist_ok=True)
        self.episodes_per_shard, self.encoding, self.quality = episodes_per_shard, image_encoding, jpeg_quality
        self.description = description
        self._tmp: list[Path] = []
        self._lengths: list[int] = []
        self._bytes = 0
        self._file: Any = None
        self._shapes: dict[str, tuple] | None = None
        self._count = 0
        self._closed = False

    # -- one episode -> Example bytes
    def encode_episode(self, ep: dict) -> bytes:
        """The serialised ``tf.train.Example`` for ``ep`` (validates it against earlier episodes)."""
        steps, obs = ep["steps"], ep["steps"]["observation"]
        action = np.asarray(steps["action"], dtype=np.float32)
        if action.ndim != 2 or action.shape[0] == 0:
            raise ValueError(f"episode {self._count}: steps/action must be (T, A) with T > 0, got {action.shape}")
        T = action.shape[0]
        feats: dict[str, tuple[str, Any]] = {"steps/action": ("float", action.ravel())}
        shapes: dict[str, tuple] = {"action": action.shape[1:]}
        for key in ("image", "wrist_image"):
            if obs.get(key) is None:
                continue
            encoded, shape = self._images(obs[key], T, key)
            feats[f"steps/observation/{key}"] = ("bytes", encoded)
            shapes[key] = shape
        if "image" not in shapes:
            raise ValueError(f"episode {self._count}: steps/observation/image is required")
        if obs.get("state") is not None:
            state = np.asarray(obs["state"], dtype=np.float32).reshape(T, -1)
            feats["steps/observation/state"] = ("float", state.ravel())
            shapes["state"] = state.shape[1:]
        instr = steps.get("language_instruction", "")
        instr = [instr] * T if isinstance(instr, str) else list(instr)
        if len(instr) != T:
            raise ValueError(f"episode {self._count}: {len(instr)} instructions for {T} steps")
        feats["steps/language_instruction"] = ("bytes", [s.encode("utf-8") for s in instr])
        defaults = {"is_first": np.arange(T) == 0, "is_last": np.arange(T) == T - 1,
                    "is_terminal": np.arange(T) == T - 1}
        for key, default in defaults.items():
            v = np.asarray(steps.get(key, default), dtype=bool).reshape(T)
            feats[f"steps/{key}"] = ("int", v.astype(np.int64))
        for key, default in (("reward", (np.arange(T) == T - 1)), ("discount", np.ones(T))):
            v = np.asarray(steps.get(key, default), dtype=np.float32).reshape(T)
            feats[f"steps/{key}"] = ("float", v)
        meta = ep.get("episode_metadata", {}).get("file_path", f"episode_{self._count}")
        feats["episode_metadata/file_path"] = ("bytes", [str(meta).encode("utf-8")])
        if self._shapes is None:
            self._shapes = shapes
        elif shapes != self._shapes:
            raise ValueError(f"episode {self._count}: feature shapes {shapes} differ from the "
                             f"dataset's {self._shapes}")
        return encode_example(feats)

    def _images(self, imgs: Any, T: int, key: str) -> tuple[list[bytes], tuple]:
        if isinstance(imgs, (list, tuple)) and imgs and isinstance(imgs[0], (bytes, bytearray)):
            if len(imgs) != T:
                raise ValueError(f"episode {self._count}: {len(imgs)} {key} images for {T} steps")
            return [bytes(b) for b in imgs], decode_image(imgs[0]).shape
        arr = np.asarray(imgs)
        if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[0] != T:
            raise ValueError(f"episode {self._count}: steps/observation/{key} must be (T,H,W,C) "
                             f"uint8 with T={T}, got {arr.shape} {arr.dtype}")
        return [encode_image(a, self.encoding, self.quality) for a in arr], arr.shape[1:]

    def write_episode(self, ep: dict) -> None:
        """Append one episode (see the class docstring for its form)."""
        if self._closed:
            raise RuntimeError("RldsWriter is closed")
        record = frame_record(self.encode_episode(ep))
        if self._file is None or self._lengths[-1] >= self.episodes_per_shard:
            self._next_shard()
        self._file.write(record)
        self._lengths[-1] += 1
        self._bytes += len(record)
        self._count += 1

    def _next_shard(self) -> None:
        if self._file is not None:
            self._file.close()
        tmp = self.version_dir / f".{self.name}-train.tfrecord-{len(self._tmp):05d}.tmp"
        self._file = open(tmp, "wb")
        self._tmp.append(tmp)
        self._lengths.append(0)

    def close(self) -> dict:
        """Finish: rename shards to ``-NNNNN-of-MMMMM``, remove stale shards, write the metadata.

        Returns the dataset_info dict."""
        if self._closed:
            raise RuntimeError("RldsWriter is already closed")
        if self._file is not None:
            self._file.close()
        if self._shapes is None:
            raise ValueError(f"{self.version_dir}: no episodes were written")
        n = len(self._tmp)
        final = [self.version_dir / f"{self.name}-train.tfrecord-{i:05d}-of-{n:05d}" for i in range(n)]
        for old in self.version_dir.glob(f"{self.name}-train.tfrecord-*"):
            if old not in final:
                old.unlink()
        for tmp, dst in zip(self._tmp, final):
            os.replace(tmp, dst)
        s = self._shapes
        features = build_features(tuple(s["image"]), tuple(s["wrist_image"]) if "wrist_image" in s else None,
                                  int(s["state"][0]) if "state" in s else None, int(s["action"][0]),
                                  self.encoding)
        info = {"citation": "", "description": self.description, "fileFormat": "tfrecord",
                "moduleName": f"{self.name}.{self.name}", "name": self.name,
                "releaseNotes": {self.version: "Written by lada.data.rlds."},
                "splits": [{"filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
                            "name": "train", "numBytes": str(self._bytes),
                            "shardLengths": [str(x) for x in self._lengths]}],
                "version": self.version}
        atomic_write_json(self.version_dir / "features.json", features)
        atomic_write_json(self.version_dir / "dataset_info.json", info)
        self._closed = True
        return info

    def abort(self) -> None:
        """Drop what was written (temporary shards only; a previous dataset stays intact)."""
        if self._file is not None:
            self._file.close()
        for tmp in self._tmp:
            tmp.unlink(missing_ok=True)
        self._closed = True

    def __enter__(self) -> "RldsWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._closed:
            return
        if exc_type is None:
            self.close()
        else:
            self.abort()
