"""The Parquet frames schemas, importable without torch (``lada ingest`` and ``lada label`` need
no tensors; importing torch would add ~2 s to each of their stage runs).

``FRAMES_SCHEMA`` is what `lada ingest` writes (one row per step); `lada label` appends
``LABEL_FIELDS``.
"""

from __future__ import annotations

import pyarrow as pa

FRAMES_SCHEMA = pa.schema([
    pa.field("dataset", pa.string(), nullable=False),
    pa.field("episode_id", pa.string(), nullable=False),
    pa.field("step", pa.int32(), nullable=False),
    pa.field("is_first", pa.bool_(), nullable=False),
    pa.field("is_last", pa.bool_(), nullable=False),
    pa.field("instruction", pa.string(), nullable=False),
    pa.field("image", pa.binary(), nullable=False),          # encoded JPEG/PNG bytes
    pa.field("wrist_image", pa.binary(), nullable=True),
    pa.field("state", pa.list_(pa.float32()), nullable=True),
    pa.field("action", pa.list_(pa.float32(), 7), nullable=False),   # canonical
    pa.field("raw_action", pa.list_(pa.float32()), nullable=False),  # as stored in the source
])
LABEL_FIELDS = [
    pa.field("translation", pa.int16(), nullable=False),
    pa.field("rotation", pa.int16(), nullable=False),
    pa.field("gripper", pa.int16(), nullable=False),
    pa.field("description", pa.string(), nullable=False),
]
LABELLED_SCHEMA = pa.schema(list(FRAMES_SCHEMA) + LABEL_FIELDS)
