"""TFDS metadata and episode Examples: features.json build/parse, ``tf.train.Example`` encode/decode.

An RLDS episode is one ``tf.train.Example`` with its per-step features flattened the way TFDS
serialises a ``Dataset`` feature: key ``steps/observation/image`` is a bytes list of T encoded
images, ``steps/action`` a float list of T*7 values, bools are int64 lists. A record that is not a
usable episode raises :class:`EpisodeError` (file, record index, key); a features.json this code
cannot interpret raises :class:`DatasetLayoutError`.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from lada.data.tfrecord_io import RldsError

_TFDS = "tensorflow_datasets.core.features."


# ----------------------------------------------------------------------------- tf.train.Example
def _example_class() -> type:
    """``tensorflow.Example`` (tensorflow/core/example/{example,feature}.proto) built in a PRIVATE
    descriptor pool. Why: generated ``*_pb2`` modules (the ``tfrecord`` package's, TensorFlow's)
    register ``tensorflow.BytesList`` etc. in protobuf's global pool, and two registrations of the
    same names collide ("duplicate symbol 'tensorflow.BytesList'"), so importing ``tfrecord``'s
    copy made TensorFlow unimportable in the same process (and vice versa). Same wire format."""
    f = descriptor_pb2.FileDescriptorProto(name="lada/tf_example.proto", package="tensorflow",
                                           syntax="proto3")
    fd = descriptor_pb2.FieldDescriptorProto
    rep, opt, msg = fd.LABEL_REPEATED, fd.LABEL_OPTIONAL, fd.TYPE_MESSAGE
    for name, ftype in (("BytesList", fd.TYPE_BYTES), ("FloatList", fd.TYPE_FLOAT),
                        ("Int64List", fd.TYPE_INT64)):
        m = f.message_type.add(name=name)
        v = m.field.add(name="value", number=1, label=rep, type=ftype)
        if ftype != fd.TYPE_BYTES:
            v.options.packed = True
    feature = f.message_type.add(name="Feature")
    feature.oneof_decl.add(name="kind")
    for number, name in enumerate(("bytes_list", "float_list", "int64_list"), 1):
        feature.field.add(name=name, number=number, label=opt, type=msg, oneof_index=0,
                          type_name=f".tensorflow.{('BytesList', 'FloatList', 'Int64List')[number - 1]}")
    features = f.message_type.add(name="Features")
    entry = features.nested_type.add(name="FeatureEntry")
    entry.options.map_entry = True
    entry.field.add(name="key", number=1, label=opt, type=fd.TYPE_STRING)
    entry.field.add(name="value", number=2, label=opt, type=msg, type_name=".tensorflow.Feature")
    features.field.add(name="feature", number=1, label=rep, type=msg,
                       type_name=".tensorflow.Features.FeatureEntry")
    example = f.message_type.add(name="Example")
    example.field.add(name="features", number=1, label=opt, type=msg, type_name=".tensorflow.Features")
    pool = descriptor_pool.DescriptorPool()
    pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("tensorflow.Example"))


Example = _example_class()


# ----------------------------------------------------------------------------- errors
class DatasetLayoutError(RldsError, ValueError):
    """A directory that is not a TFDS version directory (names the path and the missing key)."""


class EpisodeError(RldsError):
    """A record whose framing is fine but whose content is not a usable episode."""

    def __init__(self, file: str, record_index: int, key: str, reason: str) -> None:
        self.file, self.record_index, self.key, self.reason = str(file), record_index, key, reason
        super().__init__(f"{file}: record {record_index}: key {key!r}: {reason}")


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


# ----------------------------------------------------------------------------- Example decode / encode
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
        example = Example.FromString(bytes(data))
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


def encode_image(img: np.ndarray, encoding: str, quality: int) -> bytes:
    """(H, W, C) uint8 -> JPEG (at ``quality``) or PNG bytes."""
    from PIL import Image

    buf = io.BytesIO()
    pil = Image.fromarray(img[..., 0] if img.shape[-1] == 1 else img)
    if encoding == "jpeg":
        pil.save(buf, format="JPEG", quality=quality)
    else:
        pil.save(buf, format="PNG")
    return buf.getvalue()


def encode_example(feats: dict[str, tuple[str, Any]]) -> bytes:
    """{key: ("bytes"|"float"|"int", values)} -> serialised ``tf.train.Example`` (keys sorted so
    the bytes are reproducible)."""
    ex = Example()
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
