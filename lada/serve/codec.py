"""msgpack with numpy arrays, in openpi's wire format (``openpi_client.msgpack_numpy``).

An array travels as the map ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str,
b"shape": [..]}`` and a numpy scalar as ``{b"__npgeneric__": True, b"data": item, b"dtype": ..}``,
so messages packed here unpack with openpi's client and the other way round. Decoding is strict:
object, void and structured dtypes are refused, and the byte count must equal the shape's; any
failure is a :class:`CodecError` (a ``ValueError``) that names what was wrong, never a crash.
No pickle anywhere.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np


IMAGE_KEY, PROMPT_KEY = "observation/image", "prompt"     # the request's keys (openpi's names)
# the other observations of openpi's LIBERO example, read where the policy's model reads them
WRIST_IMAGE_KEY, STATE_KEY = "observation/wrist_image", "observation/state"
INPUT_KEYS = {"image": IMAGE_KEY, "wrist_image": WRIST_IMAGE_KEY, "state": STATE_KEY}   # policy input -> key


class CodecError(ValueError):
    """An undecodable or malformed message."""


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
        raise TypeError(f"unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def _dtype(value: Any) -> np.dtype:
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    if not isinstance(value, str):
        raise CodecError(f"array dtype must be a string, got {type(value).__name__}")
    try:
        dt = np.dtype(value)
    except TypeError as e:
        raise CodecError(f"unknown array dtype {value!r}") from e
    if dt.kind in ("V", "O") or dt.fields is not None or dt.subdtype is not None:
        raise CodecError(f"unsupported array dtype {value!r}")
    return dt


def _unpack_hook(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        dt = _dtype(obj.get(b"dtype"))
        data, shape = obj.get(b"data"), obj.get(b"shape")
        if not isinstance(data, bytes):
            raise CodecError("array data must be bytes")
        if not isinstance(shape, (list, tuple)) or not all(isinstance(s, int) and s >= 0 for s in shape):
            raise CodecError(f"array shape must be a list of non-negative ints, got {shape!r}")
        n = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        if n != len(data):
            raise CodecError(f"array of shape {list(shape)} and dtype {dt.str} needs {n} bytes, got {len(data)}")
        return np.frombuffer(data, dtype=dt).reshape(shape)
    if b"__npgeneric__" in obj:
        dt = _dtype(obj.get(b"dtype"))
        try:
            return dt.type(obj.get(b"data"))
        except (TypeError, ValueError, OverflowError) as e:
            raise CodecError(f"bad numpy scalar of dtype {dt.str}: {e}") from e
    return obj


def packb(obj: Any) -> bytes:
    """Python/numpy object -> msgpack bytes (arrays as openpi's ndarray maps)."""
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    """msgpack bytes -> object, arrays rebuilt (read-only views of the message); CodecError if malformed."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError(f"expected a binary msgpack message, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_unpack_hook, raw=False, strict_map_key=False)
    except CodecError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException) as e:   # ExtraData and FormatError are ValueErrors
        raise CodecError(f"undecodable msgpack: {type(e).__name__}: {e}".splitlines()[0]) from e
