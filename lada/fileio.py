"""Atomic file writes: the one helper every stage's text, JSON and small binary outputs go through.

A stage killed mid-write (Ctrl-C, OOM kill, a crashed worker) must leave either the previous file
or none, never half a file: DVC would hash the torn file as the stage's output and the next run
would read it. So the bytes go to a temporary file in the same folder (same filesystem), are
flushed and fsynced, and only then moved onto the path with ``os.replace``, which is atomic.

The temporary name is unique per call (the process id and random bytes, created with ``O_EXCL``):
a fixed name such as ``.x.tmp`` collides when two processes write the same file at once (parallel
stages, a worker pool), one replacing or truncating the other's half-written temporary. It is
created with mode 0666 and the kernel applies the process's umask, as a plain ``open()`` would,
so outputs stay readable by the group/others (``tempfile.mkstemp`` makes 0600, and restoring the
mode needs the umask, which can only be read by setting it: a race with other threads).

Standard library only: ``lada`` never imports dvc, prefect, mlflow or ``pipeline``.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import Any, Callable

__all__ = ["atomic_write", "atomic_write_json"]



def _create_temporary(folder: Path, name: str) -> tuple[int, str]:
    """An fd open for writing on a new, uniquely named file in ``folder`` (mode 0666 less the umask)."""
    while True:
        tmp = str(folder / f".{name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666), tmp
        except FileExistsError:        # 2^-32 a try: draw another name
            continue


def atomic_write(path: str | os.PathLike[str], data: str | bytes) -> Path:
    """Write ``data`` (str as UTF-8, or bytes) to ``path`` atomically, creating its parent
    folders; on any failure the temporary file is removed and the old ``path`` is untouched."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_temporary(p.parent, p.name)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def atomic_write_json(path: str | os.PathLike[str], obj: Any, *, indent: int | None = 2,
                      sort_keys: bool = True, default: Callable[[Any], Any] | None = None) -> Path:
    """``json.dumps(obj, indent=indent, sort_keys=sort_keys, default=default) + "\\n"`` written
    with :func:`atomic_write`."""
    return atomic_write(path, json.dumps(obj, indent=indent, sort_keys=sort_keys, default=default) + "\n")
