"""lada.fileio: atomic writes leave the old file or the new one, never a torn one or a stray temp."""

from __future__ import annotations

import json
import os

import pytest

from lada import fileio
from lada.fileio import atomic_write, atomic_write_json


def _temps(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def test_atomic_write_str_as_utf8_and_bytes(tmp_path):
    p = tmp_path / "sub" / "dir" / "a.txt"             # parent folders are created
    assert atomic_write(p, "héllo π\n") == p
    assert p.read_bytes() == "héllo π\n".encode("utf-8")
    b = tmp_path / "b.bin"
    atomic_write(str(b), b"\x00\x01\xff")
    assert b.read_bytes() == b"\x00\x01\xff"
    assert _temps(tmp_path) == [] and _temps(p.parent) == []


def test_overwrite_replaces_content_and_mode_is_that_of_a_plain_open(tmp_path):
    p = tmp_path / "x.json"
    p.write_text("old")
    plain = tmp_path / "plain"
    plain.write_text("")
    atomic_write(p, "new")
    assert p.read_text() == "new"
    assert _temps(tmp_path) == []
    assert p.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777   # not mkstemp's 0600


@pytest.mark.parametrize("fail_at", ["replace", "fsync"])
def test_failed_write_keeps_old_content_and_leaves_no_temp(tmp_path, monkeypatch, fail_at):
    p = tmp_path / "x.json"
    p.write_text('{"old": 1}\n')

    def boom(*a, **k):
        raise OSError("disk went away")

    monkeypatch.setattr(fileio.os, fail_at, boom)
    with pytest.raises(OSError, match="disk went away"):
        atomic_write_json(p, {"new": 2})
    monkeypatch.undo()
    assert p.read_text() == '{"old": 1}\n'
    assert _temps(tmp_path) == []


def test_keyboard_interrupt_also_cleans_up(tmp_path, monkeypatch):
    p = tmp_path / "x.txt"

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(fileio.os, "replace", interrupt)
    with pytest.raises(KeyboardInterrupt):
        atomic_write(p, "x")
    monkeypatch.undo()
    assert not p.exists() and list(tmp_path.iterdir()) == []


def test_temp_names_are_unique_per_call(tmp_path, monkeypatch):
    seen = []
    real = os.replace

    def spy(src, dst):
        seen.append(os.path.basename(src))
        real(src, dst)

    monkeypatch.setattr(fileio.os, "replace", spy)
    atomic_write(tmp_path / "x.txt", "1")
    atomic_write(tmp_path / "x.txt", "2")
    assert len(set(seen)) == 2 and all(s.startswith(".x.txt.") and s.endswith(".tmp") for s in seen)


def test_atomic_write_json_format(tmp_path):
    obj = {"b": [1, 2, {"z": 1, "a": 2}], "a": "π", "c": None}
    p = atomic_write_json(tmp_path / "m.json", obj)
    assert p.read_text(encoding="utf-8") == json.dumps(obj, indent=2, sort_keys=True) + "\n"
    atomic_write_json(p, obj, indent=1, sort_keys=False)
    assert p.read_text(encoding="utf-8") == json.dumps(obj, indent=1) + "\n"
    atomic_write_json(p, {"path": tmp_path}, default=str)
    assert json.loads(p.read_text()) == {"path": str(tmp_path)}
