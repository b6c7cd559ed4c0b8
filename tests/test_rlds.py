"""RLDS TFRecord writer/reader: round trips, framing, corruption, compatibility."""

from __future__ import annotations

import importlib.util
import io
import json
from pathlib import Path

import numpy as np
import pytest

from lada.data.rlds import (
    DatasetLayoutError, EpisodeError, RecordError, RldsWriter, encode_example, frame_record,
    iter_records, masked_crc32c, open_dataset, read_episodes,
)


def make_episode(rng: np.random.Generator, T: int, i: int, wrist: bool = True, size: int = 32) -> dict:
    obs = {"image": rng.integers(0, 256, (T, size, size, 3), dtype=np.uint8),
           "state": rng.normal(size=(T, 8)).astype(np.float32)}
    if wrist:
        obs["wrist_image"] = rng.integers(0, 256, (T, size, size, 3), dtype=np.uint8)
    return {"steps": {"observation": obs, "action": rng.normal(size=(T, 7)).astype(np.float32),
                      "language_instruction": f"task {i % 2}"},
            "episode_metadata": {"file_path": f"demo_{i}.hdf5"}}


def write(tmp: Path, eps: list[dict], encoding: str = "png", per_shard: int = 2) -> Path:
    with RldsWriter(tmp, "toy", episodes_per_shard=per_shard, image_encoding=encoding) as w:
        for ep in eps:
            w.write_episode(ep)
    return tmp / "toy" / "1.0.0"


def tfrecord_writer():
    """The `tfrecord` package's TFRecordWriter. Its example_pb2 and TensorFlow's feature_pb2 register
    the same protobuf names globally and cannot share a process, so where TensorFlow is installed
    these tests give way to the `tensorflow`-marked ones (which read tf.io.TFRecordWriter output)."""
    if importlib.util.find_spec("tensorflow") is not None:
        pytest.skip("tfrecord package and tensorflow cannot share a process (duplicate protobuf symbols)")
    from tfrecord import TFRecordWriter

    return TFRecordWriter


@pytest.fixture()
def episodes() -> list[dict]:
    rng = np.random.default_rng(0)
    return [make_episode(rng, 5 + i, i) for i in range(5)]


def test_png_round_trip_is_exact(tmp_path, episodes):
    vdir = write(tmp_path, episodes, "png")
    ds = open_dataset(vdir)
    assert [p.name for p in ds.shards] == [f"toy-train.tfrecord-{i:05d}-of-00003" for i in range(3)]
    info = json.loads((vdir / "dataset_info.json").read_text())
    assert info["splits"][0]["shardLengths"] == ["2", "2", "1"]
    got = list(read_episodes(vdir))
    assert len(got) == len(episodes)
    for ep, out in zip(episodes, got):
        T = len(ep["steps"]["action"])
        assert out.num_steps == T
        for key in ("image", "wrist_image"):
            img = out[f"steps/observation/{key}"]
            assert img.dtype == np.uint8 and np.array_equal(img, ep["steps"]["observation"][key])
        assert out["steps/action"].dtype == np.float32
        assert np.array_equal(out["steps/action"], ep["steps"]["action"])
        assert np.array_equal(out["steps/observation/state"], ep["steps"]["observation"]["state"])
        assert out["steps/is_first"].tolist() == [True] + [False] * (T - 1)
        assert out["steps/is_last"].tolist() == [False] * (T - 1) + [True]
        assert out["steps/language_instruction"] == [ep["steps"]["language_instruction"]] * T
        assert out["episode_metadata/file_path"] == ep["episode_metadata"]["file_path"]
        assert out.nested()["steps"]["observation"]["image"] is out["steps/observation/image"]


def test_jpeg_bytes_are_preserved(tmp_path, episodes):
    from PIL import Image

    encoded = []
    for ep in episodes:        # pre-encoded JPEG bytes must be stored untouched
        frames = []
        for img in ep["steps"]["observation"]["image"]:
            buf = io.BytesIO()
            Image.fromarray(img).save(buf, format="JPEG", quality=80)
            frames.append(buf.getvalue())
        ep["steps"]["observation"]["image"] = frames
        encoded.append(frames)
    vdir = write(tmp_path, episodes, "jpeg")
    got = list(read_episodes(vdir, decode_images=False))
    assert [g["steps/observation/image"] for g in got] == encoded
    decoded = next(read_episodes(vdir))["steps/observation/image"]
    assert decoded.shape == (5, 32, 32, 3) and decoded.dtype == np.uint8


def test_second_write_is_byte_identical_and_replaces_stale_shards(tmp_path, episodes):
    a = write(tmp_path / "a", episodes, "jpeg", per_shard=1)
    b = write(tmp_path / "b", episodes, "jpeg", per_shard=2)
    b = write(tmp_path / "b", episodes, "jpeg", per_shard=1)      # rewrite: 3 shards -> 5
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())
    assert not any(n.startswith(".") for n in names)
    for n in names:
        assert (a / n).read_bytes() == (b / n).read_bytes(), n


def test_flipped_byte_raises_record_error_and_can_be_skipped(tmp_path, episodes):
    vdir = write(tmp_path, episodes, "png", per_shard=5)
    shard = open_dataset(vdir).shards[0]
    offsets = [off for _, off, _ in iter_records(shard)]
    raw = bytearray(shard.read_bytes())
    raw[offsets[1] + 12 + 100] ^= 0xFF              # inside record 1's data
    shard.write_bytes(bytes(raw))
    with pytest.raises(RecordError) as info:
        list(iter_records(shard))
    err = info.value
    assert err.record_index == 1 and err.offset == offsets[1] and err.file == str(shard)
    assert "record 1" in str(err) and shard.name in str(err) and "CRC" in str(err)
    # the caller resumes after the bad record from its intact length header
    rest = list(iter_records(shard, offset=err.next_offset, start_index=2))
    assert [i for i, _, _ in rest] == [2, 3, 4]
    errors: list = []
    got = list(read_episodes(vdir, on_error="skip", errors=errors))
    assert [g.record_index for g in got] == [0, 2, 3, 4]
    assert len(errors) == 1 and isinstance(errors[0], RecordError) and errors[0].record_index == 1
    with pytest.raises(RecordError):
        list(read_episodes(vdir))


def test_truncated_file_keeps_complete_records(tmp_path, episodes):
    vdir = write(tmp_path, episodes, "png", per_shard=5)
    shard = open_dataset(vdir).shards[0]
    offsets = [off for _, off, _ in iter_records(shard)]
    raw = shard.read_bytes()
    shard.write_bytes(raw[: offsets[3] + 40])       # cut inside record 3
    errors: list = []
    got = list(read_episodes(vdir, on_error="skip", errors=errors))
    assert [g.record_index for g in got] == [0, 1, 2]
    assert np.array_equal(got[2]["steps/action"], episodes[2]["steps"]["action"])
    assert len(errors) == 1 and errors[0].record_index == 3 and "truncated" in errors[0].reason
    shard.write_bytes(raw[: offsets[4] + 5])        # cut inside record 4's header
    with pytest.raises(RecordError, match="record 4 .*truncated"):
        list(iter_records(shard))


def test_corrupt_length_header_reports_rest_of_file(tmp_path, episodes):
    vdir = write(tmp_path, episodes, "png", per_shard=5)
    shard = open_dataset(vdir).shards[0]
    offsets = [off for _, off, _ in iter_records(shard)]
    raw = bytearray(shard.read_bytes())
    raw[offsets[2] + 1] ^= 0x01
    shard.write_bytes(bytes(raw))
    errors: list = []
    assert [i for i, _, _ in iter_records(shard, on_error="skip", errors=errors)] == [0, 1]
    assert errors[0].record_index == 2 and errors[0].next_offset is None


def test_reads_files_written_by_tfrecord_package(tmp_path, episodes):
    TFRecordWriter = tfrecord_writer()

    vdir = write(tmp_path, episodes[:1], "png")      # metadata from our writer
    shard = open_dataset(vdir).shards[0]
    rng = np.random.default_rng(3)
    T = 4
    act = rng.normal(size=(T, 7)).astype(np.float32)
    from PIL import Image
    imgs = []
    for _ in range(T):
        buf = io.BytesIO()
        Image.fromarray(rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)).save(buf, format="PNG")
        imgs.append(buf.getvalue())
    w = TFRecordWriter(str(shard))
    w.write({"steps/action": (act.ravel().tolist(), "float"),
             "steps/observation/image": (imgs, "byte"),
             "steps/observation/wrist_image": (imgs, "byte"),
             "steps/observation/state": (np.zeros(T * 8).tolist(), "float"),
             "steps/language_instruction": ([b"open the drawer"] * T, "byte"),
             "steps/is_first": ([1, 0, 0, 0], "int"), "steps/is_last": ([0, 0, 0, 1], "int"),
             "steps/is_terminal": ([0, 0, 0, 1], "int"),
             "steps/reward": ([0.0, 0, 0, 1], "float"), "steps/discount": ([1.0] * T, "float"),
             "episode_metadata/file_path": ([b"x"], "byte")})
    w.close()
    (ep,) = list(read_episodes(vdir, decode_images=False))
    assert np.array_equal(ep["steps/action"], act)
    assert ep["steps/observation/image"] == imgs
    assert ep["steps/is_last"].tolist() == [False, False, False, True]
    assert ep["steps/language_instruction"][0] == "open the drawer"


def test_framing_matches_tfrecord_package(tmp_path):
    TFRecordWriter = tfrecord_writer()

    path = tmp_path / "x.tfrecord"
    w = TFRecordWriter(str(path))
    w.write({"a": ([1.0, 2.0], "float")})
    w.close()
    raw = path.read_bytes()
    data = raw[12:-4]
    assert frame_record(data) == raw
    assert masked_crc32c(b"") == 0xA282EAD8      # crc32c("") = 0, masked by the delta only
    assert encode_example({"a": ("float", [1.0, 2.0])}) == data


def test_bad_episode_content_is_episode_error(tmp_path, episodes):
    vdir = write(tmp_path, episodes[:1], "png")
    shard = open_dataset(vdir).shards[0]
    feats = {"steps/action": ("float", np.zeros(3 * 7 - 1)), "steps/is_first": ("int", [1, 0, 0]),
             "steps/observation/image": ("bytes", [b"not an image"] * 3)}
    shard.write_bytes(frame_record(encode_example(feats)) + frame_record(b"\x07garbage"))
    errors: list = []
    assert list(read_episodes(vdir, on_error="skip", errors=errors, decode_images=False)) == []
    assert [type(e) for e in errors] == [EpisodeError, EpisodeError]
    assert errors[0].key == "steps/action" and errors[1].record_index == 1
    shard.write_bytes(frame_record(encode_example({**feats, "steps/action": ("float", np.zeros(21))})))
    with pytest.raises(EpisodeError, match="undecodable image"):
        list(read_episodes(vdir))


def test_not_tfds_shaped_fails_naming_path(tmp_path):
    with pytest.raises(DatasetLayoutError, match="not a directory"):
        open_dataset(tmp_path / "nope")
    (tmp_path / "v").mkdir()
    with pytest.raises(DatasetLayoutError, match="dataset_info.json"):
        open_dataset(tmp_path / "v")


def test_writer_validates_shapes(tmp_path, episodes):
    w = RldsWriter(tmp_path, "toy")
    w.write_episode(episodes[0])
    bad = make_episode(np.random.default_rng(1), 3, 9, size=16)
    with pytest.raises(ValueError, match="episode 1"):
        w.write_episode(bad)
    w.abort()
    assert not list((tmp_path / "toy" / "1.0.0").glob("*tfrecord*"))


@pytest.mark.tensorflow
def test_tensorflow_datasets_reads_our_files(tmp_path, episodes):
    """TFDS's own builder loads what RldsWriter wrote: every step of every episode matches."""
    tfds = pytest.importorskip("tensorflow_datasets")
    vdir = write(tmp_path, episodes, "png")
    builder = tfds.builder_from_directory(str(vdir))
    assert builder.info.splits["train"].num_examples == len(episodes)
    assert builder.info.features["steps"]["observation"]["image"].shape == (32, 32, 3)
    # nested `steps` datasets: tfds.as_numpy turns them into iterables of per-step dicts
    got = list(tfds.as_numpy(builder.as_dataset(split="train")))
    assert len(got) == len(episodes)
    for ep, out in zip(episodes, got):      # one shard order, one record order: as written
        steps = list(out["steps"])
        T = len(ep["steps"]["action"])
        assert len(steps) == T
        for key in ("image", "wrist_image"):
            img = np.stack([s["observation"][key] for s in steps])
            assert img.dtype == np.uint8 and np.array_equal(img, ep["steps"]["observation"][key])
        action = np.stack([s["action"] for s in steps])
        assert action.dtype == np.float32 and np.array_equal(action, ep["steps"]["action"])
        assert np.array_equal(np.stack([s["observation"]["state"] for s in steps]),
                              ep["steps"]["observation"]["state"])
        assert [s["language_instruction"].decode() for s in steps] == \
            [ep["steps"]["language_instruction"]] * T
        assert [bool(s["is_first"]) for s in steps] == [True] + [False] * (T - 1)
        assert [bool(s["is_last"]) for s in steps] == [False] * (T - 1) + [True]
        assert out["episode_metadata"]["file_path"].decode() == ep["episode_metadata"]["file_path"]


@pytest.mark.tensorflow
def test_reads_tf_io_tfrecordwriter_examples(tmp_path, episodes):
    """Records framed by tf.io.TFRecordWriter holding tf.train.Example episodes read back exactly."""
    tf = pytest.importorskip("tensorflow")
    vdir = write(tmp_path, episodes[:1], "png")      # metadata from our writer, shard from TF
    shard = open_dataset(vdir).shards[0]
    rng = np.random.default_rng(5)
    written = []
    with tf.io.TFRecordWriter(str(shard)) as w:
        for i in range(3):
            T = 3 + i
            img = rng.integers(0, 256, (T, 32, 32, 3), dtype=np.uint8)
            act = rng.normal(size=(T, 7)).astype(np.float32)
            png = [tf.io.encode_png(x).numpy() for x in img]

            def feat(kind, values):
                cls = {"bytes": tf.train.BytesList, "float": tf.train.FloatList,
                       "int": tf.train.Int64List}[kind]
                return tf.train.Feature(**{f"{kind}_list" if kind != "int" else "int64_list":
                                           cls(value=values)})

            f = {"steps/observation/image": feat("bytes", png),
                 "steps/observation/wrist_image": feat("bytes", png),
                 "steps/observation/state": feat("float", np.zeros(T * 8, np.float32)),
                 "steps/action": feat("float", act.ravel()),
                 "steps/language_instruction": feat("bytes", [f"stack cube {i}".encode()] * T),
                 "steps/is_first": feat("int", [int(t == 0) for t in range(T)]),
                 "steps/is_last": feat("int", [int(t == T - 1) for t in range(T)]),
                 "episode_metadata/file_path": feat("bytes", [f"tf_{i}".encode()])}
            w.write(tf.train.Example(features=tf.train.Features(feature=f)).SerializeToString())
            written.append((img, act))
    got = list(read_episodes(vdir))
    assert [g.record_index for g in got] == [0, 1, 2]
    for i, (g, (img, act)) in enumerate(zip(got, written)):
        assert np.array_equal(g["steps/observation/image"], img)
        assert np.array_equal(g["steps/action"], act)
        assert g["steps/language_instruction"] == [f"stack cube {i}"] * len(act)
        assert g["steps/is_last"].tolist() == [False] * (len(act) - 1) + [True]
        assert g["episode_metadata/file_path"] == f"tf_{i}"
