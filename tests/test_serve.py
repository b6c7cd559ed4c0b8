"""`lada serve-policy` (lada.serve): openpi's WebSocket protocol around a fine-tuned checkpoint.

Fast tests run the server in this process (a background event loop); the slow ones start it as a
real process with the CLI and run the simulator through it.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).parent))
from train_fixtures import FinetuneItems, random_obs_checkpoint  # noqa: E402

from lada.policy import load_policy  # noqa: E402
from lada.serve import PolicyClient, PolicyClientFactory, PolicyServerError, wait_ready  # noqa: E402
from lada.serve import codec  # noqa: E402
from lada.serve.batching import ServedPolicy, Session  # noqa: E402
from lada.serve.server import PolicyServer, load_served  # noqa: E402
from lada.train import FinetuneConfig, finetune  # noqa: E402

torch.set_num_threads(1)
TINY = dict(batch_size=8, steps=2, eval_every=100, eval_batches=1, checkpoint_every=100, optim={"warmup_steps": 1})
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """{"l1": LaDA checkpoint, "clip_rt": CLIP-RT* checkpoint}, in run folders named as the
    pipeline names them (<variant>-<benchmark>)."""
    root = tmp_path_factory.mktemp("serve")
    out = {}
    for objective, run in (("l1", "lada-libero"), ("clip_rt", "clip_rt-libero")):
        finetune(FinetuneConfig(objective=objective, model={"chunk": 4}, **TINY), root / run,
                 train_data=FinetuneItems(16, chunk=4), heldout_data=FinetuneItems(8, chunk=4, seed=1))
        out[objective] = root / run / "model.pt"
    return out


@contextlib.contextmanager
def running(checkpoint=None, load=None, ready=True, **kw):
    """A PolicyServer on a free loopback port in a background thread; yields (server, url) once
    it is bound (and, with ``ready``, once the policy is loaded)."""
    server = PolicyServer(load or (lambda: load_served(checkpoint)), "127.0.0.1", 0, **kw)
    loop = asyncio.new_event_loop()
    stop = loop.create_future()
    bound = threading.Event()
    errors = []

    def main():
        async def go():
            task = asyncio.ensure_future(server.run(stop=stop))
            while server.bound_port is None and not task.done():
                await asyncio.sleep(0.01)
            bound.set()
            await task
        try:
            loop.run_until_complete(go())
        except BaseException as e:  # surfaced below
            errors.append(e)
            bound.set()

    t = threading.Thread(target=main, daemon=True)
    t.start()
    assert bound.wait(60) and not errors, errors
    url = f"ws://127.0.0.1:{server.bound_port}"
    if ready:
        wait_ready(url, timeout_s=60)
    try:
        yield server, url
    finally:
        loop.call_soon_threadsafe(lambda: stop.done() or stop.set_result(None))
        t.join(30)
        assert not errors, errors


def _images(n, seed=0, size=64):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(n)]


def _same_actions(got, expected):
    """A batched forward pass equals the per-request one up to float rounding (its matmuls sum
    in another order); the gripper command exactly."""
    assert got.shape == expected.shape and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(got[:, 6], expected[:, 6])


def _healthz(url):
    try:
        with urllib.request.build_opener(urllib.request.ProxyHandler({})).open(
                url.replace("ws://", "http://") + "/healthz", timeout=5) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code


# -- codec -------------------------------------------------------------------------------------

def test_codec_uses_openpis_ndarray_maps_and_round_trips():
    arrays = {"u8": np.arange(24, dtype=np.uint8).reshape(2, 4, 3), "f32": np.linspace(-1, 1, 14, dtype=np.float32).reshape(2, 7),
              "i64": np.array([-3, 7], dtype=np.int64), "f64be": np.array([1.5, 2.5], dtype=">f8"), "empty": np.zeros((0, 7), np.float32)}
    msg = {**arrays, "s": "open the drawer", "scalar": np.float32(0.25), "nested": {"x": [1, 2.0, None]}}
    raw = codec.packb(msg)
    plain = msgpack.unpackb(raw, raw=False)             # what any msgpack reader sees
    assert plain["u8"] == {b"__ndarray__": True, b"data": arrays["u8"].tobytes(), b"dtype": "|u1", b"shape": [2, 4, 3]}
    assert plain["f32"][b"dtype"] == "<f4" and plain["scalar"][b"__npgeneric__"] is True
    back = codec.unpackb(raw)
    for k, a in arrays.items():
        assert back[k].dtype == a.dtype and back[k].shape == a.shape
        np.testing.assert_array_equal(back[k], a)
    assert back["s"] == "open the drawer" and back["scalar"] == np.float32(0.25) and back["nested"] == {"x": [1, 2.0, None]}
    with pytest.raises(TypeError):
        codec.packb({"o": np.array([object()], dtype=object)})


@pytest.mark.parametrize("payload, match", [
    (b"\xc1", "undecodable"),                                               # never-used msgpack byte
    (codec.packb({"a": 1})[:-1], "undecodable"),                            # truncated
    (codec.packb({"a": 1}) + b"\x00", "undecodable"),                       # trailing bytes
    (msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 5, b"dtype": "<f4", b"shape": [2]}), "needs 8 bytes"),
    (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}), "unsupported array dtype"),
    (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "[('a', '<f4')]", b"shape": [0]}), "dtype"),
    (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "nope", b"shape": [0]}), "unknown array dtype"),
    (msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}), "shape"),
    (msgpack.packb({b"__ndarray__": True, b"data": "text", b"dtype": "<f4", b"shape": [0]}), "bytes"),
])
def test_codec_refuses_malformed_messages(payload, match):
    with pytest.raises(codec.CodecError, match=match):
        codec.unpackb(payload)


# -- batching ------------------------------------------------------------------------------------

@pytest.mark.parametrize("objective", ["l1", "clip_rt"])
def test_batched_inference_equals_per_request_predict(checkpoints, objective):
    served = ServedPolicy(load_policy(checkpoints[objective]))
    ref = load_policy(checkpoints[objective])
    images = _images(5) + _images(3, seed=1, size=48)                     # two image shapes in one batch
    prompts = ["open the drawer", "pick up the red block", "put the bowl on the plate", "open the drawer"] * 2
    sessions = [Session() for _ in images]
    for s, g in zip(sessions, [0.0, 1.0] * 4):
        s.gripper = g                                                      # connections in different states
    expected = []
    for im, p, s in zip(images, prompts, sessions):
        if objective == "clip_rt":
            ref.gripper = s.gripper
        expected.append(ref.predict(im, p))
    got = served.infer_batch(images, prompts, sessions)
    for g, e in zip(got, expected):
        assert g.shape == e.shape == (served.chunk, 7) and g.dtype == np.float32
        _same_actions(g, e)
    if objective == "clip_rt":
        assert [s.gripper for s in sessions] == [float(e[0, 6] > 0) for e in expected]


# -- protocol --------------------------------------------------------------------------------------

@pytest.mark.parametrize("objective", ["l1", "clip_rt"])
def test_round_trip_with_a_real_client_equals_the_in_process_policy(checkpoints, objective):
    ref = load_policy(checkpoints[objective])
    with running(checkpoints[objective]) as (server, url), PolicyClient(url) as client:
        for episode in range(2):
            client.reset()
            ref.reset()
            for i, im in enumerate(_images(4, seed=episode)):
                got = client.predict(im, "open the drawer")
                assert got.dtype == np.float32 and got.shape == (client.chunk, 7) and got.flags.writeable
                np.testing.assert_array_equal(got, ref.predict(im, "open the drawer"))
                assert set(client.last_timing) >= {"infer_ms", "queue_ms", "batch_size", "total_ms"}
                assert client.last_timing["infer_ms"] > 0


def test_metadata_describes_the_checkpoint_and_the_action_convention(checkpoints):
    ck = checkpoints["l1"]
    with running(ck) as (server, url), PolicyClient(url) as client:
        m = client.metadata
    assert m["checkpoint_sha256"] == hashlib.sha256(ck.read_bytes()).hexdigest()
    assert (m["variant"], m["benchmark"], m["policy"], m["stateful"]) == ("lada", "libero", "LadaPolicy", False)
    assert m["action_space"] == "osc_pose" and m["chunk"] == 4 and m["action_shape"] == [4, 7]
    assert m["gripper"] == {"open": -1.0, "close": 1.0, "binarised": True}
    units = m["action_units"]
    assert units["layout"] == ["dx", "dy", "dz", "rx", "ry", "rz", "gripper"]
    assert (units["position_scale_m"], units["rotation_scale_rad"], units["control_hz"]) == (0.05, 0.5, 20)
    assert m["image_size"] == 64 and 0 < m["crop_scale"] <= 1
    assert set(m["observation_keys"]) == {"observation/image", "prompt"}
    assert m["reply_keys"] == ["actions", "server_timing"]
    assert m["eval_protocol"]["camera"] == "agentview" and m["eval_protocol"]["image_size"] > 0
    assert m["max_batch"] == 8 and m["max_wait_ms"] == 5.0 and m["max_message_bytes"] == 16 << 20
    with running(checkpoints["clip_rt"]) as (server, url), PolicyClient(url) as client:
        m = client.metadata
    assert (m["variant"], m["policy"], m["stateful"], m["chunk"]) == ("clip_rt", "ClipRtPolicy", False, 1)


def _good():
    return {"observation/image": _images(1)[0], "prompt": "open the drawer"}


MALFORMED = {
    "missing image": codec.packb({"prompt": "open the drawer"}),
    "missing prompt": codec.packb({"observation/image": _images(1)[0]}),
    "float image": codec.packb({**_good(), "observation/image": _images(1)[0].astype(np.float32)}),
    "grey image": codec.packb({**_good(), "observation/image": _images(1)[0][..., 0]}),
    "RGBA image": codec.packb({**_good(), "observation/image": np.zeros((8, 8, 4), np.uint8)}),
    "empty image": codec.packb({**_good(), "observation/image": np.zeros((0, 8, 3), np.uint8)}),
    "image as list": codec.packb({**_good(), "observation/image": [[1, 2, 3]]}),
    "prompt not a string": codec.packb({**_good(), "prompt": 3}),
    "not a map": codec.packb([1, 2, 3]),
    "undecodable": b"\xc1\xc1\xc1",
    "short array bytes": msgpack.packb({"observation/image": {b"__ndarray__": True, b"data": b"\x00" * 10, b"dtype": "|u1",
                                                              b"shape": [4, 4, 3]}, "prompt": "x"}),
    "oversized": codec.packb({**_good(), "observation/image": np.zeros((200, 200, 3), np.uint8)}),   # 120 kB > 64 KiB
}


def test_every_malformed_request_gets_a_one_line_error_and_the_connection_stays_usable(checkpoints):
    with running(checkpoints["l1"], max_message_bytes=64 << 10) as (server, url):
        with connect(url, compression=None, max_size=None, proxy=None) as ws:
            codec.unpackb(ws.recv(timeout=30))                             # metadata
            for name, payload in [*MALFORMED.items(), ("text frame", "hello")]:
                ws.send(payload)
                reply = codec.unpackb(ws.recv(timeout=30))
                assert set(reply) == {"error"}, name
                assert isinstance(reply["error"], str) and reply["error"] and "\n" not in reply["error"], name
                ws.send(codec.packb(_good()))                             # the same connection still serves
                ok = codec.unpackb(ws.recv(timeout=30))
                assert ok["actions"].shape == (4, 7) and ok["actions"].dtype == np.float32, name
        assert "exceeds max_message_bytes" in _error_of(url, MALFORMED["oversized"])
        assert "uint8" in _error_of(url, MALFORMED["float image"])
        assert "missing" in _error_of(url, MALFORMED["missing prompt"])
        with PolicyClient(url) as client:                                  # the client raises it
            with pytest.raises(PolicyServerError, match="missing"):
                client._call({"prompt": "x"})
            with pytest.raises(ValueError, match="uint8"):
                client.predict(np.zeros((8, 8, 3), np.float32), "x")     # checked before sending
            assert client.predict(_images(1)[0], "x").shape == (4, 7)


def _error_of(url, payload):
    with connect(url, compression=None, max_size=None, proxy=None) as ws:
        ws.recv(timeout=30)
        ws.send(payload)
        return codec.unpackb(ws.recv(timeout=30))["error"]


def test_a_client_disconnecting_mid_request_harms_no_other_client(checkpoints):
    ref = load_policy(checkpoints["l1"])
    images = _images(6)
    with running(checkpoints["l1"]) as (server, url), PolicyClient(url) as steady:
        for i in range(3):
            ws = connect(url, compression=None, max_size=None, proxy=None)
            ws.recv(timeout=30)
            ws.send(codec.packb(_good()))
            if i % 2:
                ws.socket.shutdown(2)                                     # abrupt: no close frame
                ws.socket.close()
            else:
                ws.close()                                                # a close frame before the reply
            got = steady.predict(images[i], "open the drawer")    # may share a batch with the dropped one
            _same_actions(got, ref.predict(images[i], "open the drawer"))
        deadline = time.monotonic() + 10
        while server.connections != 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert server.connections == 1                                    # the dropped ones are cleaned up
        with PolicyClient(url) as fresh:                                  # and the server still accepts
            np.testing.assert_array_equal(fresh.predict(images[5], "x"), ref.predict(images[5], "x"))


def test_two_clients_at_once_are_batched_and_each_gets_its_own_answer(checkpoints):
    ref = load_policy(checkpoints["l1"])
    prompts = ["open the drawer", "pick up the red block"]
    imgs = [_images(12, seed=s) for s in (0, 1)]
    with running(checkpoints["l1"]) as (server, url):
        clients = [PolicyClient(url), PolicyClient(url)]
        barrier = threading.Barrier(2)
        out: list[list[np.ndarray]] = [[], []]

        def go(k):
            for im in imgs[k]:
                barrier.wait(30)
                out[k].append(clients[k].predict(im, prompts[k]))

        threads = [threading.Thread(target=go, args=(k,)) for k in (0, 1)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        for c in clients:
            c.close()
        batches = list(server.batches)
    for k in (0, 1):
        assert len(out[k]) == len(imgs[k])
        for got, im in zip(out[k], imgs[k]):
            _same_actions(got, ref.predict(im, prompts[k]))
    assert max(batches) == 2 and sum(batches) == 24                      # micro-batched, none lost


def test_healthz_answers_200_only_once_the_policy_is_loaded(checkpoints):
    release = threading.Event()

    def slow_load():
        assert release.wait(60)
        return load_served(checkpoints["l1"])

    with running(load=slow_load, ready=False) as (server, url):
        assert _healthz(url) == 503
        with pytest.raises(Exception):
            PolicyClient(url, open_timeout_s=5)                           # WebSocket refused while loading
        release.set()
        wait_ready(url, timeout_s=60)
        assert _healthz(url) == 200
        with PolicyClient(url) as client:
            assert client.predict(_images(1)[0], "x").shape == (4, 7)


def test_loopback_is_the_default_address_and_the_cli_has_both_serve_commands():
    import inspect

    from typer.testing import CliRunner

    from pipeline.cli import app
    from pipeline.stages.serve import serve_policy
    assert inspect.signature(PolicyServer).parameters["host"].default == "127.0.0.1"
    assert inspect.signature(serve_policy).parameters["host"].default.default == "127.0.0.1"
    names = {c.name for c in app.registered_commands}
    assert {"serve", "serve-policy"} <= names                              # Prefect's `lada serve` is untouched
    res = CliRunner().invoke(app, ["serve-policy", "--checkpoint", "/nonexistent.pt"])
    assert res.exit_code != 0


# -- real processes --------------------------------------------------------------------------------

@contextlib.contextmanager
def serve_process(checkpoint, *args):
    env = dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "serve-policy", "--checkpoint", str(checkpoint),
                             "--port", "0", "--threads", "1", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        deadline = time.monotonic() + 120
        url = None
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"listening on (ws://[\d.]+:\d+)/", line)
            url = m.group(1) if m else None
        assert url, "".join(lines)
        threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True).start()
        wait_ready(url, timeout_s=120)
        yield proc, url
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)


def _listen_address(port: int) -> str | None:
    """The local address a LISTEN socket on ``port`` is bound to, from /proc/net/tcp."""
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        ip_hex, port_hex = local.split(":")
        if state == "0A" and int(port_hex, 16) == port:
            return ".".join(str(int(ip_hex[i:i + 2], 16)) for i in (6, 4, 2, 0))
    return None


@pytest.mark.slow
def test_serve_policy_process_binds_loopback_serves_and_stops_on_sigterm(checkpoints):
    ref = load_policy(checkpoints["clip_rt"])
    with serve_process(checkpoints["clip_rt"]) as (proc, url):
        assert url.startswith("ws://127.0.0.1:")
        port = int(url.rsplit(":", 1)[1])
        if Path("/proc/net/tcp").exists():
            assert _listen_address(port) == "127.0.0.1"
        assert _healthz(url) == 200
        with PolicyClient(url) as client:
            assert client.metadata["variant"] == "clip_rt"
            for im in _images(5):
                np.testing.assert_array_equal(client.predict(im, "open the drawer"), ref.predict(im, "open the drawer"))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0


class _Recording:
    """A factory whose policy logs (image sha256, actions) of every query: two runs that log the
    same sequence saw the same frames and executed the same actions."""

    def __init__(self, inner, log):
        self.inner, self.log = inner, log

    def __call__(self):
        policy, log = self.inner(), self.log

        class Logged:
            def predict(self, image, instruction):
                a = np.asarray(policy.predict(image, instruction))
                log.append((hashlib.sha256(np.ascontiguousarray(image).tobytes()).hexdigest(), a.copy()))
                return a

            def reset(self):
                getattr(policy, "reset", lambda: None)()

        return Logged()


@pytest.mark.slow
@pytest.mark.parametrize("objective", ["l1", "clip_rt"])
def test_evaluation_through_the_server_equals_in_process(checkpoints, objective, tmp_path):
    import functools

    from lada.sim.base import get_suite
    from lada.sim.rollout import evaluate, read_records
    from pipeline.stages.evaluate import run_evaluation

    os.environ.setdefault("MUJOCO_GL", "egl")
    task = get_suite("libero_object")[0]
    proto = {"max_steps": 12, "num_wait_steps": 2}
    ck = checkpoints[objective]
    keep = ("suite", "task_id", "init_index", "seed", "success", "steps", "failure_reason")
    with serve_process(ck) as (proc, url):
        # the evaluator with a client factory: identical frames and actions, query by query
        logs = {"local": [], "served": []}
        recs = {}
        for name, inner in (("local", functools.partial(load_policy, str(ck))), ("served", PolicyClientFactory(url))):
            evaluate(_Recording(inner, logs[name]), [task], proto, workers=0, out_parquet=tmp_path / f"{name}.parquet",
                     inits=[0, 1])
            recs[name] = sorted(tuple(r[k] for k in keep) for r in read_records(tmp_path / f"{name}.parquet"))
        assert recs["local"] == recs["served"] and len(recs["local"]) == 2
        assert len(logs["local"]) == len(logs["served"]) > 2
        for (h1, a1), (h2, a2) in zip(logs["local"], logs["served"]):
            assert h1 == h2
            np.testing.assert_array_equal(a1, a2)

        if objective != "l1":
            return
        # `lada eval`'s runner given the URL (what --policy-url passes; through a worker process,
        # which builds its client from the factory) against the checkpoint in this process
        class Run:
            def log_fn(self, *a):
                pass

            def log_artifact(self, *a):
                pass

        section = {"protocol": proto}
        by = {src: run_evaluation(src, [task], section, tmp_path / name, Run(), 2, workers, {})
              for name, src, workers in (("ck", ck, 0), ("url", url, 1))}
        rows = {name: sorted(tuple(r[k] for k in keep) for r in read_records(tmp_path / name / "episodes.parquet"))
                for name in ("ck", "url")}
        assert rows["ck"] == rows["url"] == recs["local"]
        assert by[ck]["overall"] == by[url]["overall"]


# -- observation inputs beyond the agentview frame (openpi's LIBERO-example keys) ------------------------

OBS = ("image", "wrist_image", "state")


@pytest.fixture(scope="module")
def obs_checkpoint(tmp_path_factory):
    """A random tiny LaDA model reading the agentview frame, the wrist frame and the robot state."""
    return random_obs_checkpoint(tmp_path_factory.mktemp("obs") / "lada-libero" / "model.pt", OBS)


def _state(seed):
    return (np.random.default_rng(seed).normal(0, 0.1, 8) + np.arange(8) * 0.1).astype(np.float32)


def test_a_policy_reading_wrist_and_state_is_served_as_it_answers_in_process(obs_checkpoint, checkpoints):
    ref = load_policy(obs_checkpoint)
    assert ref.inputs == OBS
    with running(obs_checkpoint) as (server, url), PolicyClient(url) as client:
        m = client.metadata
        assert m["inputs"] == list(OBS) and client.inputs == OBS
        assert set(m["observation_keys"]) == {"observation/image", "observation/wrist_image", "observation/state", "prompt"}
        assert "axis-angle" in m["observation_keys"]["observation/state"]
        for i, (im, wr) in enumerate(zip(_images(3), _images(3, seed=5, size=48))):
            got = client.predict(im, "open the drawer", wrist_image=wr, state=_state(i))
            np.testing.assert_array_equal(got, ref.predict(im, "open the drawer", wrist_image=wr, state=_state(i)))
        # openpi's LIBERO client sends the state as float64 too
        np.testing.assert_array_equal(client.predict(im, "x", wrist_image=wr, state=_state(0).astype(np.float64)),
                                      ref.predict(im, "x", wrist_image=wr, state=_state(0)))
        good = {"observation/image": _images(1)[0], "observation/wrist_image": _images(1)[0],
                "observation/state": _state(0), "prompt": "x"}
        for drop, match in (("observation/wrist_image", "missing"), ("observation/state", "missing")):
            with pytest.raises(PolicyServerError, match=match):
                client._call({k: v for k, v in good.items() if k != drop})
        for key, bad, match in (("observation/state", np.zeros(7, np.float32), r"shape \(8,\)"),
                                ("observation/state", np.array(["a"] * 8), "numbers"),
                                ("observation/state", np.full(8, np.nan, np.float32), "finite"),
                                ("observation/wrist_image", np.zeros((8, 8), np.uint8), r"\(H, W, 3\)")):
            with pytest.raises(PolicyServerError, match=match):
                client._call({**good, key: bad})
        assert client.predict(im, "x", wrist_image=wr, state=_state(1)).shape == (4, 7)   # still serving
    # requests of two wrist-frame shapes in one batch: each as its own predict
    served = ServedPolicy(load_policy(obs_checkpoint))
    ims, wrs = _images(4), _images(2, seed=1) + _images(2, seed=2, size=40)
    extras = [{"wrist_image": w, "state": _state(i)} for i, w in enumerate(wrs)]
    got = served.infer_batch(ims, ["open the drawer"] * 4, [Session() for _ in ims], extras)
    for g, im, e in zip(got, ims, extras):
        _same_actions(g, ref.predict(im, "open the drawer", **e))
    # an image-only policy's server ignores the keys it does not read (an openpi client sends all)
    plain = load_policy(checkpoints["l1"])
    with running(checkpoints["l1"]) as (server, url), PolicyClient(url) as client:
        assert client.metadata["inputs"] == ["image"] and client.inputs == ("image",)
        np.testing.assert_array_equal(client.predict(im, "x", wrist_image=wr, state=_state(0)), plain.predict(im, "x"))


def test_a_clip_rt_policy_reading_wrist_and_state_is_served_as_it_answers_in_process(tmp_path):
    """CLIP-RT* reads what LaDA reads (issue 39): its server asks for the same keys and answers each
    request as the policy does in process, one at a time and in a batch."""
    path = random_obs_checkpoint(tmp_path / "clip_rt-libero" / "model.pt", OBS, objective="clip_rt")
    ref = load_policy(path)
    assert ref.inputs == OBS
    with running(path) as (server, url), PolicyClient(url) as client:
        m = client.metadata
        assert m["policy"] == "ClipRtPolicy" and m["inputs"] == list(OBS)
        assert set(m["observation_keys"]) == {"observation/image", "observation/wrist_image", "observation/state", "prompt"}
        for i, (im, wr) in enumerate(zip(_images(3), _images(3, seed=5, size=48))):
            got = client.predict(im, "open the drawer", wrist_image=wr, state=_state(i))
            np.testing.assert_array_equal(got, ref.predict(im, "open the drawer", wrist_image=wr, state=_state(i)))
        with pytest.raises(PolicyServerError, match="missing"):
            client._call({"observation/image": _images(1)[0], "observation/state": _state(0), "prompt": "x"})
    served = ServedPolicy(load_policy(path))
    ims, wrs = _images(4), _images(4, seed=1)
    extras = [{"wrist_image": w, "state": _state(i)} for i, w in enumerate(wrs)]
    got = served.infer_batch(ims, ["open the drawer"] * 4, [Session() for _ in ims], extras)
    for g, im, e in zip(got, ims, extras):
        _same_actions(g, ref.predict(im, "open the drawer", **e))
    # the answers depend on the wrist frame and the state: the batch is not one answer repeated
    alone = [ref.predict(ims[0], "open the drawer", wrist_image=w, state=_state(i) * 50) for i, w in enumerate(wrs)]
    assert len({a.tobytes() for a in alone}) > 1


class _Logged:
    """A factory whose policy logs (frame sha256s, state, actions) of every query and passes on what
    the wrapped policy reads: two evaluations that log the same saw and did the same."""

    def __init__(self, inner, log):
        self.inner, self.log = inner, log

    def inputs(self):
        from lada.sim.episode import factory_inputs
        return factory_inputs(self.inner)

    def __call__(self):
        from lada.sim.episode import policy_inputs
        policy, log = self.inner(), self.log

        def sha(a):
            return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()

        class Logged:
            inputs = policy_inputs(policy)

            def predict(self, image, instruction, **extras):
                a = np.asarray(policy.predict(image, instruction, **extras))
                log.append((sha(image), sha(extras["wrist_image"]), extras["state"].tolist(), a.copy()))
                return a

            def reset(self):
                getattr(policy, "reset", lambda: None)()

        return Logged()


class _SceneEnv:
    """A fake scene for the fast test: random frames and a state indexed by a position that the
    commanded x motion moves; the wrist camera only with ``wrist=True``."""

    FRAMES = np.random.default_rng(3).integers(0, 256, (16, 64, 64, 3), dtype=np.uint8)

    def __init__(self, task, wrist=False, **render_options):
        self.wrist = wrist

    def reset(self, init_index):
        self.x = float(init_index)

    def step(self, action):
        self.x += 1.0 + 4.0 * float(np.asarray(action)[0])
        return self.x >= 9.0

    def render(self):
        k = int(abs(self.x) * 3) % 16
        views = {"agentview": self.FRAMES[k]}
        if self.wrist:
            views["robot0_eye_in_hand"] = self.FRAMES[(k * 5 + 1) % 16]
        return views

    def robot_state(self):
        return (np.arange(8) * 0.1 + self.x * 0.01).astype(np.float32)

    def close(self):
        pass


def test_evaluation_of_a_wrist_and_state_policy_through_the_server_equals_in_process(obs_checkpoint, tmp_path,
                                                                                      monkeypatch):
    import functools

    from lada.sim import pool
    from lada.sim.base import EvalProtocol, TaskSpec
    from lada.sim.rollout import evaluate, read_records

    monkeypatch.setattr("lada.sim.base.make_env", _SceneEnv)
    proto = EvalProtocol(max_steps=24, num_wait_steps=1, image_size=64, action_chunk=4)
    tasks = [TaskSpec("fake_scene", t, f"task{t}", "open the drawer", 3, proto) for t in range(2)]
    keep = ("suite", "task_id", "init_index", "seed", "success", "steps", "failure_reason")
    logs, recs, protos = {"local": [], "served": []}, {}, {}
    try:
        with running(obs_checkpoint) as (server, url):
            for name, inner in (("local", functools.partial(load_policy, str(obs_checkpoint))),
                                ("served", PolicyClientFactory(url))):
                out = evaluate(_Logged(inner, logs[name]), tasks, None, workers=0,
                               out_parquet=tmp_path / f"{name}.parquet", inits=[0, 1, 2])
                recs[name] = sorted(tuple(r[k] for k in keep) for r in read_records(tmp_path / f"{name}.parquet"))
                protos[name] = out["protocol"]
    finally:
        for cache in pool.LOCAL_CACHES:
            if cache.key is not None and cache.key[0] == "fake_scene":
                cache.drop()
    assert recs["local"] == recs["served"] and len(recs["local"]) == 6
    assert protos["local"] == protos["served"] and protos["local"]["fake_scene"]["wrist"] is True
    assert len(logs["local"]) == len(logs["served"]) > 6
    assert len({h for _, h, _, _ in logs["local"]}) > 1                          # the wrist frames vary
    for (i1, w1, s1, a1), (i2, w2, s2, a2) in zip(logs["local"], logs["served"]):
        assert (i1, w1, s1) == (i2, w2, s2)
        np.testing.assert_array_equal(a1, a2)


@pytest.mark.slow
def test_libero_evaluation_of_a_wrist_and_state_policy_through_the_server_equals_in_process(obs_checkpoint, tmp_path):
    import functools

    from lada.sim.base import get_suite
    from lada.sim.rollout import evaluate, read_records

    os.environ.setdefault("MUJOCO_GL", "egl")
    task = get_suite("libero_object")[0]
    proto = {"max_steps": 12, "num_wait_steps": 2}
    keep = ("suite", "task_id", "init_index", "seed", "success", "steps", "failure_reason")
    logs, recs = {"local": [], "served": []}, {}
    with running(obs_checkpoint) as (server, url):
        for name, inner in (("local", functools.partial(load_policy, str(obs_checkpoint))),
                            ("served", PolicyClientFactory(url))):
            out = evaluate(_Logged(inner, logs[name]), [task], proto, workers=0, out_parquet=tmp_path / f"{name}.parquet",
                           inits=[0, 1])
            assert out["protocol"]["libero_object"]["wrist"] is True
            recs[name] = sorted(tuple(r[k] for k in keep) for r in read_records(tmp_path / f"{name}.parquet"))
    assert recs["local"] == recs["served"] and len(recs["local"]) == 2
    assert all(r[-1] in ("", "timeout") for r in recs["local"])                 # no input went missing
    assert len(logs["local"]) == len(logs["served"]) > 2
    for (i1, w1, s1, a1), (i2, w2, s2, a2) in zip(logs["local"], logs["served"]):
        assert (i1, w1, s1) == (i2, w2, s2) and i1 != w1 and len(s1) == 8
        np.testing.assert_array_equal(a1, a2)


def test_lada_eval_takes_a_policy_url_and_checks_it_before_anything_runs(tmp_path, checkpoints):
    from typer.testing import CliRunner

    from pipeline.cli import app
    base = ["eval", "--benchmark", "libero", "--variant", "lada", "--out", str(tmp_path / "o")]
    r = CliRunner().invoke(app, base)
    assert r.exit_code == 2 and "exactly one of --checkpoint and --policy-url" in r.output
    r = CliRunner().invoke(app, [*base, "--policy-url", "http://127.0.0.1:9"])
    assert r.exit_code == 2 and "ws://HOST:PORT" in r.output
    r = CliRunner().invoke(app, [*base, "--policy-url", "ws://127.0.0.1:9"])         # nothing listens there
    assert r.exit_code == 2 and "no policy server at ws://127.0.0.1:9" in r.output
    with running(checkpoints["l1"]) as (server, url):
        r = CliRunner().invoke(app, ["eval", "--benchmark", "mimicgen", "--variant", "lada", "--out", str(tmp_path / "o"),
                                     "--policy-url", url])
    assert r.exit_code == 2 and "serves a libero checkpoint, not mimicgen" in r.output
    assert not (tmp_path / "o").exists()
