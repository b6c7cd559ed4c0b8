"""RLDS datasets in the TFDS on-disk layout, read and written without TensorFlow.

Layout: ``<out_dir>/<name>/<version>/{dataset_info.json, features.json,
<name>-train.tfrecord-NNNNN-of-MMMMM}``. Each record is one ``tf.train.Example`` holding a whole
episode, its per-step features flattened the way TFDS serialises a ``Dataset`` feature: key
``steps/observation/image`` is a bytes list of T encoded images, ``steps/action`` a float list of
T*7 values, bools are int64 lists. TFRecord framing: uint64 LE length, masked crc32c of the
length, data, masked crc32c of the data.

Reading streams one record at a time (memory bounded by the largest record). Damage is reported as
:class:`RecordError` (framing/CRC/truncation: file, record index, byte offset) or
:class:`EpisodeError` (a record that is not a usable episode: file, record index, key); with
``on_error="skip"`` both are collected and reading goes on.
"""

from __future__ import annotations

import io
import json
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Literal

import crc32c
import numpy as np
from tfrecord import example_pb2

_MASK_DELTA = 0xA282EAD8
_HEADER = 12            # uint64 length + uint32 masked crc
_FOOTER = 4
_TFDS = "tensorflow_datasets.core.features."
OnError = Literal["raise", "skip"]


# ----------------------------------------------------------------------------- errors
class RldsError(Exception):
    """Base class of everything this module reports about bad input."""


class DatasetLayoutError(RldsError, ValueError):
    """A directory that is not a TFDS version directory (names the path and the missing key)."""


class RecordError(RldsError):
    """A TFRecord framing problem: data CRC mismatch, bad length header, or a truncated file.

    ``next_offset`` is where the next record starts when the length header was intact (so a
    caller can resume there with :func:`iter_records`), else None (rest of the file unreadable).
    """

    def __init__(self, file: str, record_index: int, offset: int, reason: str,
                 next_offset: int | None = None) -> None:
        self.file, self.record_index, self.offset = str(file), record_index, offset
        self.reason, self.next_offset = reason, next_offset
        super().__init__(f"{file}: record {record_index} at byte {offset}: {reason}")


class EpisodeError(RldsError):
    """A record whose framing is fine but whose content is not a usable episode."""

    def __init__(self, file: str, record_index: int, key: str, reason: str) -> None:
        self.file, self.record_index, self.key, self.reason = str(file), record_index, key, reason
        super().__init__(f"{file}: record {record_index}: key {key!r}: {reason}")


# ----------------------------------------------------------------------------- framing
def masked_crc32c(data: bytes | memoryview) -> int:
    """TFRecord's masked CRC-32C of ``data``."""
    crc = crc32c.crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def frame_record(data: bytes) -> bytes:
    """One TFRecord frame around ``data``."""
    length = struct.pack("<Q", len(data))
    return b"".join((length, struct.pack("<I", masked_crc32c(length)), data,
                     struct.pack("<I", masked_crc32c(data))))


def iter_records(path: str | os.PathLike, *, offset: int = 0, start_index: int = 0,
                 on_error: OnError = "raise", errors: list | None = None
                 ) -> Iterator[tuple[int, int, bytes]]:
    """Yield ``(record_index, byte_offset, data)`` for each record of one TFRecord file.

    A data-CRC mismatch raises :class:`RecordError` with ``next_offset`` set (resume with
    ``iter_records(path, offset=e.next_offset, start_index=e.record_index + 1)``), or with
    ``on_error="skip"`` is appended to ``errors`` and reading goes on. A truncated tail or a
    corrupt length header ends the file with a RecordError (every complete record before it is
    yielded first).
    """
    path = str(path)
    size = os.path.getsize(path)
    index = start_index

    def fail(err: RecordError) -> None:
        if on_error == "raise":
            raise err
        if errors is not None:
            errors.append(err)

    with open(path, "rb") as f:
        f.seek(offset)
        pos = offset
        while pos < size:
            header = f.read(_HEADER)
            if len(header) < _HEADER:
                fail(RecordError(path, index, pos, f"truncated: {len(header)} of {_HEADER} header bytes"))
                return
            (length,) = struct.unpack("<Q", header[:8])
            (length_crc,) = struct.unpack("<I", header[8:])
            if masked_crc32c(header[:8]) != length_crc:
                fail(RecordError(path, index, pos, "length header CRC mismatch; rest of file unreadable"))
                return
            end = pos + _HEADER + length + _FOOTER
            if end > size:
                fail(RecordError(path, index, pos,
                                 f"truncated: record needs {end - pos} bytes, file has {size - pos}"))
                return
            data = f.read(length)
            (data_crc,) = struct.unpack("<I", f.read(_FOOTER))
            if masked_crc32c(data) != data_crc:
                fail(RecordError(path, index, pos, "data CRC mismatch", next_offset=end))
            else:
                yield index, pos, data
            pos = end
            index += 1


# ----------------------------------------------------------------------------- features.json
@dataclass(frozen=True)
class FeatureSpec:
    """One leaf of a TFDS features.json, by its flat serialised key."""

    key: str                    # e.g. "steps/observation/image"
    kind: str                   # "tensor" | "image" | "text"
    dtype: str                  # numpy dtype name, "string" for text
    shape: tuple[int, ...]      # per step (per example outside steps); -1 = unknown
    encoding: str | None = None  # image encoding format ("jpeg" / "png")
    in_steps: bool = False


def parse_features(node: dict, prefix: str = "", in_steps: bool = False) -> dict[str, FeatureSpec]:
    """features.json (TFDS FeatureConnector JSON) -> {flat key: FeatureSpec}."""
    out: dict[str, FeatureSpec] = {}
    if "featuresDict" in node:
        for name, child in node["featuresDict"].get("features", {}).items():
            out.update(parse_features(child, f"{prefix}{name}/", in_steps))
    elif "sequence" in node:
        out.update(parse_features(node["sequence"]["feature"], prefix, True))
    elif "image" in node:
        img = node["image"]
        dims = tuple(int(d) for d in img.get("shape", {}).get("dimensions", []))
        out[prefix[:-1]] = FeatureSpec(prefix[:-1], "image", img.get("dtype", "uint8"), dims,
                                       img.get("encodingFormat", "png"), in_steps)
    elif "text" in node:
        out[prefix[:-1]] = FeatureSpec(prefix[:-1], "text", "string", (), None, in_steps)
    elif "tensor" in node:
        t = node["tensor"]
        dims = tuple(int(d) for d in t.get("shape", {}).get("dimensions", []))
        out[prefix[:-1]] = FeatureSpec(prefix[:-1], "tensor", t.get("dtype", "float32"), dims,
                                       None, in_steps)
    else:
        raise DatasetLayoutError(f"features.json: unsupported feature at {prefix[:-1]!r}: "
                                 f"{sorted(node)}")
    return out


def _tensor(shape: tuple[int, ...], dtype: str, doc: str, scalar: bool = False) -> dict:
    cls = "scalar.Scalar" if scalar else "tensor_feature.Tensor"
    dims = {"dimensions": [str(d) for d in shape]} if shape else {}
    return {"pythonClassName": _TFDS + cls,
            "tensor": {"shape": dims, "dtype": dtype, "encoding": "none"}, "description": doc}


def _image(shape: tuple[int, ...], encoding: str, doc: str) -> dict:
    return {"pythonClassName": _TFDS + "image_feature.Image",
            "image": {"shape": {"dimensions": [str(d) for d in shape]}, "dtype": "uint8",
                      "encodingFormat": encoding}, "description": doc}


def _dict(features: dict) -> dict:
    return {"pythonClassName": _TFDS + "features_dict.FeaturesDict",
            "featuresDict": {"features": features}}


def build_features(image_shape: tuple[int, int, int], wrist_shape: tuple[int, int, int] | None,
                   state_dim: int | None, action_dim: int, encoding: str) -> dict:
    """features.json for an OXE-keyed RLDS dataset (what TFDS would write for this spec)."""
    obs = {"image": _image(image_shape, encoding, "Main camera RGB observation.")}
    if wrist_shape is not None:
        obs["wrist_image"] = _image(wrist_shape, encoding, "Wrist camera RGB observation.")
    if state_dim is not None:
        obs["state"] = _tensor((state_dim,), "float32", "Robot proprioceptive state.")
    text = {"pythonClassName": _TFDS + "text_feature.Text", "text": {}}
    steps = _dict({
        "action": _tensor((action_dim,), "float32", "Robot action."),
        "discount": _tensor((), "float32", "Discount if provided, default to 1.", True),
        "is_first": _tensor((), "bool", "True on first step of the episode.", True),
        "is_last": _tensor((), "bool", "True on last step of the episode.", True),
        "is_terminal": _tensor((), "bool", "True on last step if the episode is terminal.", True),
        "language_instruction": {**text, "description": "Language Instruction."},
        "observation": _dict(obs),
        "reward": _tensor((), "float32", "Reward if provided, 1 on final step for demos.", True),
    })
    return _dict({
        "episode_metadata": _dict({"file_path": {**text, "description": "Path to the original data file."}}),
        "steps": {"pythonClassName": _TFDS + "dataset_feature.Dataset",
                  "sequence": {"feature": steps, "length": "-1"}},
    })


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


# ----------------------------------------------------------------------------- decoding
@dataclass
class Episode:
    """One decoded episode. ``features`` maps flat keys to arrays: per-step keys have a leading T
    axis (images (T,H,W,C) uint8 when decoded, else a list of T encoded bytes; text a list of T
    str); other keys (``episode_metadata/...``) keep their own shape (text as str)."""

    file: str
    record_index: int
    num_steps: int
    features: dict[str, Any]

    def __getitem__(self, key: str) -> Any:
        return self.features[key]

    def __contains__(self, key: str) -> bool:
        return key in self.features

    def nested(self) -> dict:
        """The writer's nested form: {"steps": {"observation": {...}, ...}, "episode_metadata": ...}."""
        out: dict = {}
        for key, value in self.features.items():
            node = out
            *parents, leaf = key.split("/")
            for p in parents:
                node = node.setdefault(p, {})
            node[leaf] = value
        return out


def decode_image(data: bytes) -> np.ndarray:
    """Encoded JPEG/PNG bytes -> (H, W, C) uint8."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        if im.mode not in ("RGB", "L"):
            im = im.convert("RGB")
        arr = np.asarray(im)
    return arr if arr.ndim == 3 else arr[..., None]


def _values(feature: Any) -> tuple[str, Any]:
    kind = feature.WhichOneof("kind")
    if kind == "bytes_list":
        return kind, list(feature.bytes_list.value)
    if kind == "float_list":
        return kind, np.asarray(feature.float_list.value, dtype=np.float32)
    if kind == "int64_list":
        return kind, np.asarray(feature.int64_list.value, dtype=np.int64)
    return "empty", np.zeros(0, dtype=np.float32)


def decode_example(data: bytes, specs: dict[str, FeatureSpec], *, file: str, record_index: int,
                   decode_images: bool = True) -> Episode:
    """Parse one serialised ``tf.train.Example`` episode against its features.json specs."""
    try:
        example = example_pb2.Example.FromString(bytes(data))
    except Exception as e:  # noqa: BLE001 - protobuf raises its own DecodeError type per backend
        raise EpisodeError(file, record_index, "<record>", f"not a tf.train.Example: {e}") from e
    raw = {k: _values(v) for k, v in example.features.feature.items()}
    num_steps = _count_steps(raw, specs, file, record_index)
    out: dict[str, Any] = {}
    for key in sorted(raw):
        kind, vals = raw[key]
        spec = specs.get(key)
        in_steps = spec.in_steps if spec is not None else key.startswith("steps/")
        if kind == "bytes_list":
            if spec is not None and spec.kind == "image":
                out[key] = _decode_images(vals, spec, num_steps, file, record_index) \
                    if decode_images else vals
            else:
                try:
                    text = [v.decode("utf-8") for v in vals]
                except UnicodeDecodeError as e:
                    raise EpisodeError(file, record_index, key, f"not UTF-8 text: {e}") from e
                out[key] = text if in_steps else (text[0] if len(text) == 1 else text)
            continue
        shape = tuple(spec.shape) if spec is not None else ()
        per = int(np.prod(shape)) if spec is not None and -1 not in shape else None
        if in_steps:
            if per is None:
                per = vals.size // num_steps if num_steps and vals.size % num_steps == 0 else -1
                shape = (per,) if per > 1 else ()
            if per < 0 or vals.size != num_steps * per:
                raise EpisodeError(file, record_index, key,
                                   f"has {vals.size} values, expected {num_steps} steps x {per}")
            vals = vals.reshape((num_steps, *shape))
        elif per is not None and vals.size == per:
            vals = vals.reshape(shape)
        if spec is not None and spec.dtype == "bool":
            vals = vals.astype(bool)
        elif spec is not None and spec.dtype not in ("string",) and kind != "empty":
            vals = vals.astype(spec.dtype, copy=False)
        out[key] = vals
    return Episode(str(file), record_index, num_steps, out)


def _count_steps(raw: dict, specs: dict[str, FeatureSpec], file: str, record_index: int) -> int:
    """T, from the first step-level key whose length per step is known."""
    for key in ("steps/is_first", "steps/is_last", "steps/reward"):
        if key in raw:
            return len(raw[key][1])
    for key, (kind, vals) in sorted(raw.items()):
        spec = specs.get(key)
        if spec is not None and spec.in_steps and (spec.kind in ("image", "text") or spec.shape == ()):
            return len(vals)
    raise EpisodeError(file, record_index, "steps/is_first", "cannot tell the number of steps")


def _decode_images(vals: list[bytes], spec: FeatureSpec, num_steps: int, file: str,
                   record_index: int) -> np.ndarray:
    if len(vals) != num_steps:
        raise EpisodeError(file, record_index, spec.key,
                           f"{len(vals)} images for {num_steps} steps")
    frames = []
    for i, b in enumerate(vals):
        try:
            frames.append(decode_image(b))
        except Exception as e:  # noqa: BLE001 - PIL raises many types for bad bytes
            raise EpisodeError(file, record_index, spec.key, f"step {i}: undecodable image: {e}") from e
        if frames[-1].shape != frames[0].shape:
            raise EpisodeError(file, record_index, spec.key,
                               f"step {i}: image shape {frames[-1].shape} != {frames[0].shape}")
    if not frames:
        return np.zeros((0, *[max(d, 0) for d in spec.shape]), dtype=np.uint8)
    return np.stack(frames)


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
def _encode_image(img: np.ndarray, encoding: str, quality: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    pil = Image.fromarray(img[..., 0] if img.shape[-1] == 1 else img)
    if encoding == "jpeg":
        pil.save(buf, format="JPEG", quality=quality)
    else:
        pil.save(buf, format="PNG")
    return buf.getvalue()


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
        return [_encode_image(a, self.encoding, self.quality) for a in arr], arr.shape[1:]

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
        _atomic_json(self.version_dir / "features.json", features)
        _atomic_json(self.version_dir / "dataset_info.json", info)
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


def encode_example(feats: dict[str, tuple[str, Any]]) -> bytes:
    """{key: ("bytes"|"float"|"int", values)} -> serialised ``tf.train.Example`` (keys sorted so
    the bytes are reproducible)."""
    ex = example_pb2.Example()
    for key in sorted(feats):
        kind, values = feats[key]
        f = ex.features.feature[key]
        if kind == "bytes":
            f.bytes_list.value.extend(values)
        elif kind == "float":
            f.float_list.value.extend(np.asarray(values, dtype=np.float32).tolist())
        elif kind == "int":
            f.int64_list.value.extend(np.asarray(values, dtype=np.int64).tolist())
        else:
            raise ValueError(f"unknown feature kind {kind!r} for {key}")
    return ex.SerializeToString(deterministic=True)


def _atomic_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)
