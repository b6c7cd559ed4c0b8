"""TFRecord framing without TensorFlow: masked CRC-32C, one frame per record, a streaming reader.

A record is: uint64 LE length, masked crc32c of the length, data, masked crc32c of the data.
Damage (data CRC mismatch, corrupt length header, truncated file) is reported as
:class:`RecordError` naming the file, record index and byte offset; with ``on_error="skip"`` it is
collected and reading goes on where the framing allows.
"""

from __future__ import annotations

import os
import struct
from typing import Iterator, Literal

import crc32c

_MASK_DELTA = 0xA282EAD8
_HEADER = 12            # uint64 length + uint32 masked crc
_FOOTER = 4
OnError = Literal["raise", "skip"]


# ----------------------------------------------------------------------------- errors
class RldsError(Exception):
    """Base class of everything the RLDS modules report about bad input."""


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
