"""A WebSocket policy server speaking openpi's protocol (docs/deployment.md).

``ws://HOST:PORT/``: on connect the server sends one msgpack map of metadata (:func:`policy_metadata`);
then each binary message ``{"observation/image": (H, W, 3) uint8, "prompt": str}`` is answered with
``{"actions": (K, 7) float32, "server_timing": {"infer_ms", "queue_ms", "batch_size"}}``. A policy
whose model reads more (metadata ``inputs``) also needs openpi's LIBERO-example keys
``"observation/wrist_image"`` (H, W, 3) uint8 and/or ``"observation/state"`` (8,) float; keys the
policy does not read are ignored, so one openpi client talks to either kind. A malformed
request gets ``{"error": "<one line>"}`` and the connection stays open. ``{"reset": true}`` clears the
connection's policy state (CLIP-RT*'s record of its last gripper command) and is answered ``{"reset": true}``. ``GET /healthz``
answers 200 once the policy is loaded (503 before; WebSocket upgrades are refused with 503 too).

Requests from concurrent connections are micro-batched: the batcher takes the first waiting request,
waits at most ``max_wait_ms`` for up to ``max_batch - 1`` more, and runs them as one forward pass on a
single inference thread (the event loop keeps reading and answering meanwhile). ``max_batch=1``
serves each request alone.
"""

from __future__ import annotations

import asyncio
import http
import logging
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from lada.serve import codec
from lada.serve.batching import ServedPolicy, Session, sha256_file

log = logging.getLogger("lada.serve")

PROTOCOL = "openpi-websocket/msgpack-numpy"
IMAGE_KEY, PROMPT_KEY = codec.IMAGE_KEY, codec.PROMPT_KEY
WRIST_IMAGE_KEY, STATE_KEY = codec.WRIST_IMAGE_KEY, codec.STATE_KEY
STATE_LAYOUT = ("eef position (3, m), eef orientation axis-angle (3, rad), gripper finger joint positions (2): "
                "robosuite's robot0_eef_pos, quat2axisangle(robot0_eef_quat), robot0_gripper_qpos, as openpi's "
                "LIBERO example sends it")
MAX_IMAGE_SIDE = 4096
MAX_PROMPT_CHARS = 4096

ACTION_SPACES = {
    "osc_pose": {
        "layout": ["dx", "dy", "dz", "rx", "ry", "rz", "gripper"],
        "units": "robosuite OSC_POSE deltas in [-1, 1] per step (20 Hz): dx,dy,dz x 0.05 m, "
                 "rx,ry,rz (axis-angle) x 0.5 rad; clipped to [-1, 1]",
        "position_scale_m": 0.05, "rotation_scale_rad": 0.5, "control_hz": 20,
        "gripper": {"open": -1.0, "close": 1.0, "binarised": True},
    },
    "canonical": {
        "layout": ["dx", "dy", "dz", "rx", "ry", "rz", "gripper"],
        "units": "metric deltas per control step (20 Hz): dx,dy,dz in metres, rx,ry,rz (axis-angle) in radians",
        "position_scale_m": 1.0, "rotation_scale_rad": 1.0, "control_hz": 20,
        "gripper": {"open": 0.0, "close": 1.0, "binarised": True},
    },
}


class RequestError(ValueError):
    """A request the server answers with ``{"error": ...}``."""


def _one_line(text: str, limit: int = 300) -> str:
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _guess_names(checkpoint: Path, policy_cls: type) -> tuple[str, str]:
    """(variant, benchmark) from the run folder ``models/finetune/<variant>-<benchmark>/``; else the
    first registered variant that ``policy_cls`` serves (lada.variants) and "unknown"."""
    from lada.variants import VARIANT_NAMES, variant_for_policy
    variant, benchmark = variant_for_policy(policy_cls).name, "unknown"
    name = checkpoint.resolve().parent.name
    if name == "checkpoints":
        name = checkpoint.resolve().parent.parent.name
    for v in sorted(VARIANT_NAMES, key=len, reverse=True):
        for b in ("libero", "mimicgen"):
            if name == f"{v}-{b}":
                return v, b
    return variant, benchmark


def _benchmark_protocol(benchmark: str) -> dict[str, Any] | None:
    """The benchmark's evaluation protocol (first default suite): the camera the policy was evaluated with."""
    if benchmark not in ("libero", "mimicgen"):
        return None
    from lada.sim.base import MIMICGEN_VARIANTS, get_suite
    suite = "libero_object" if benchmark == "libero" else next(iter(MIMICGEN_VARIANTS))
    p = get_suite(suite)[0].protocol
    return {"suite": suite, "camera": p.camera, "image_size": p.image_size, "actions_per_query": p.action_chunk,
            "num_wait_steps": p.num_wait_steps, "wait_action": list(p.wait_action), "max_steps": p.max_steps}


def policy_metadata(checkpoint: str | Path, served: ServedPolicy, variant: str | None = None,
                    benchmark: str | None = None, max_message_bytes: int | None = None) -> dict[str, Any]:
    """What the server sends on connect: enough for a robot client to check it talks to the right
    checkpoint and to convert the actions it gets."""
    checkpoint = Path(checkpoint)
    gv, gb = _guess_names(checkpoint, type(served.policy))
    variant, benchmark = variant or gv, benchmark or gb
    space = served.policy.action_space
    return {
        "protocol": PROTOCOL,
        "checkpoint": str(checkpoint),
        "checkpoint_sha256": sha256_file(checkpoint),
        "variant": variant,
        "benchmark": benchmark,
        "policy": "ClipRtPolicy" if served.is_clip_rt else "LadaPolicy",
        "stateful": False,                  # no answer depends on earlier queries (CLIP-RT* decides its gripper each step)
        "action_space": space,
        "action_units": ACTION_SPACES[space],
        "gripper": ACTION_SPACES[space]["gripper"],
        "chunk": served.chunk,
        "action_shape": [served.chunk, 7],
        "image_size": served.image_size,
        "crop_scale": float(served.policy.crop_scale),
        "eval_protocol": _benchmark_protocol(benchmark),
        "inputs": list(served.inputs),
        "observation_keys": _observation_keys(served),
        "reply_keys": ["actions", "server_timing"],
        "max_message_bytes": max_message_bytes,
    }


def _observation_keys(served: ServedPolicy) -> dict[str, str]:
    """The request keys the served policy reads, each with what it must hold."""
    keys = {IMAGE_KEY: "(H, W, 3) uint8 RGB, any H, W (resized to image_size)"}
    if "wrist_image" in served.inputs:
        keys[WRIST_IMAGE_KEY] = "(H, W, 3) uint8 RGB of the wrist camera (robot0_eye_in_hand), any H, W"
    if "state" in served.inputs:
        keys[STATE_KEY] = f"({served.state_dim},) float robot state: {STATE_LAYOUT}"
    keys[PROMPT_KEY] = "str, the task instruction"
    return keys


def _check_image(img: Any, key: str) -> np.ndarray:
    if not isinstance(img, np.ndarray):
        raise RequestError(f"{key!r} must be a msgpack-numpy array, got {type(img).__name__}")
    if img.dtype != np.uint8:
        raise RequestError(f"{key!r} must be uint8, got {img.dtype}")
    if img.ndim != 3 or img.shape[-1] != 3 or not (0 < img.shape[0] <= MAX_IMAGE_SIDE and 0 < img.shape[1] <= MAX_IMAGE_SIDE):
        raise RequestError(f"{key!r} must have shape (H, W, 3) with 0 < H, W <= {MAX_IMAGE_SIDE}, got {list(img.shape)}")
    return img


def _check_state(state: Any, dim: int) -> np.ndarray:
    if not isinstance(state, np.ndarray):
        raise RequestError(f"{STATE_KEY!r} must be a msgpack-numpy array, got {type(state).__name__}")
    if state.dtype.kind not in "fiu":
        raise RequestError(f"{STATE_KEY!r} must hold numbers, got dtype {state.dtype}")
    if state.shape != (dim,):
        raise RequestError(f"{STATE_KEY!r} must have shape ({dim},), got {list(state.shape)}")
    out = state.astype(np.float32)
    if not np.isfinite(out).all():
        raise RequestError(f"{STATE_KEY!r} must be finite")
    return out


def parse_request(msg: Any, inputs: tuple[str, ...] = ("image",), state_dim: int = 8
                  ) -> tuple[np.ndarray, str, dict[str, np.ndarray]] | None:
    """A decoded message -> (image, prompt, extras), or None for a reset; RequestError if malformed.
    ``inputs``: what the policy reads (``ServedPolicy.inputs``); ``extras`` holds the wrist frame
    (``wrist_image``) and the state (``state``, float32 (state_dim,)) where it reads them. Other
    keys are ignored."""
    if not isinstance(msg, dict):
        raise RequestError(f"request must be a msgpack map, got {type(msg).__name__}")
    if msg.get("reset") is True and IMAGE_KEY not in msg:
        return None
    need = [codec.INPUT_KEYS[n] for n in ("image", "wrist_image", "state") if n in inputs] + [PROMPT_KEY]
    missing = [k for k in need if k not in msg]
    if missing:
        raise RequestError(f"missing key(s) {missing}; expected {', '.join(repr(k) for k in need)}")
    img, prompt = _check_image(msg[IMAGE_KEY], IMAGE_KEY), msg[PROMPT_KEY]
    if not isinstance(prompt, str):
        raise RequestError(f"{PROMPT_KEY!r} must be a string, got {type(prompt).__name__}")
    if len(prompt) > MAX_PROMPT_CHARS:
        raise RequestError(f"{PROMPT_KEY!r} longer than {MAX_PROMPT_CHARS} characters")
    extras: dict[str, np.ndarray] = {}
    if "wrist_image" in inputs:
        extras["wrist_image"] = _check_image(msg[WRIST_IMAGE_KEY], WRIST_IMAGE_KEY)
    if "state" in inputs:
        extras["state"] = _check_state(msg[STATE_KEY], state_dim)
    return img, prompt, extras


@dataclass
class _Pending:
    image: np.ndarray
    prompt: str
    session: Session
    future: asyncio.Future
    t_enqueued: float = field(default_factory=time.perf_counter)
    extras: dict[str, np.ndarray] = field(default_factory=dict)     # wrist frame, state (parse_request)


class PolicyServer:
    """Serve one policy; ``load`` builds it (in the inference thread) after the socket is bound,
    so ``/healthz`` can answer 503 while the checkpoint loads."""

    def __init__(self, load: Callable[[], tuple[ServedPolicy, dict[str, Any]]], host: str = "127.0.0.1",
                 port: int = 8000, max_batch: int = 8, max_wait_ms: float = 5.0,
                 max_message_bytes: int = 16 << 20) -> None:
        if max_batch < 1 or not 0 <= max_wait_ms <= 5.0 or max_message_bytes < 1024:
            raise ValueError(f"need max_batch >= 1, 0 <= max_wait_ms <= 5, max_message_bytes >= 1024; "
                             f"got {max_batch}, {max_wait_ms}, {max_message_bytes}")
        self._load, self.host, self.port = load, host, port
        self.max_batch, self.max_wait_s, self.max_message_bytes = max_batch, max_wait_ms / 1000.0, max_message_bytes
        self.served: ServedPolicy | None = None
        self.metadata: dict[str, Any] | None = None
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lada-infer")
        self._queue: asyncio.Queue[_Pending] | None = None
        self.bound_port: int | None = None
        self.batches: list[int] = []            # sizes of the batches run (the last 10000)
        self.connections = 0                    # open WebSocket connections

    # -- HTTP -------------------------------------------------------------------------------
    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        ready = self.served is not None
        if request.path.split("?", 1)[0] == "/healthz":
            if ready:
                return connection.respond(http.HTTPStatus.OK, "OK\n")
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "loading\n")
        if not ready:
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, "policy loading\n")
        return None

    # -- WebSocket ---------------------------------------------------------------------------
    async def _handler(self, ws: ServerConnection) -> None:
        session = Session()
        self.connections += 1
        try:
            await ws.send(codec.packb(self.metadata))
            while True:
                msg = await ws.recv()
                t0 = time.perf_counter()
                try:
                    if isinstance(msg, str):
                        raise RequestError("text frame: send binary msgpack")
                    if len(msg) > self.max_message_bytes:
                        raise RequestError(f"message of {len(msg)} bytes exceeds max_message_bytes {self.max_message_bytes}")
                    assert self.served is not None
                    req = parse_request(codec.unpackb(msg), self.served.inputs, self.served.state_dim)
                    if req is None:
                        session.reset()
                        await ws.send(codec.packb({"reset": True}))
                        continue
                    fut = asyncio.get_running_loop().create_future()
                    assert self._queue is not None
                    await self._queue.put(_Pending(req[0], req[1], session, fut, t0, req[2]))
                    actions, timing = await fut
                    reply = {"actions": actions, "server_timing": {**timing, "total_ms": (time.perf_counter() - t0) * 1e3}}
                except (codec.CodecError, RequestError) as e:
                    reply = {"error": _one_line(str(e))}
                except Exception as e:  # inference failed: answer it, keep serving
                    log.exception("inference failed")
                    reply = {"error": _one_line(f"inference failed: {type(e).__name__}: {e}")}
                await ws.send(codec.packb(reply))
        except ConnectionClosed:
            pass
        finally:
            self.connections -= 1

    async def _batcher(self) -> None:
        assert self._queue is not None
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self._queue.get()]
            deadline = loop.time() + self.max_wait_s
            # each connection has at most one request in flight: never wait for more than are open
            while len(batch) < min(self.max_batch, self.connections):
                try:
                    batch.append(self._queue.get_nowait())
                    continue
                except asyncio.QueueEmpty:
                    pass
                left = deadline - loop.time()
                if left <= 0:
                    break
                try:
                    batch.append(await asyncio.wait_for(self._queue.get(), left))
                except asyncio.TimeoutError:
                    break
            t_start = time.perf_counter()
            try:
                results = await loop.run_in_executor(self._executor, self._infer, batch)
                infer_ms = (time.perf_counter() - t_start) * 1e3
                for p, a in zip(batch, results):
                    if not p.future.done():
                        p.future.set_result((a, {"infer_ms": infer_ms, "queue_ms": (t_start - p.t_enqueued) * 1e3,
                                                 "batch_size": len(batch)}))
            except Exception as e:
                for p in batch:
                    if not p.future.done():
                        p.future.set_exception(e)
            self.batches = (self.batches + [len(batch)])[-10000:]

    def _infer(self, batch: list[_Pending]) -> list[np.ndarray]:
        assert self.served is not None
        return self.served.infer_batch([p.image for p in batch], [p.prompt for p in batch], [p.session for p in batch],
                                       [p.extras for p in batch])

    async def run(self, ready: Callable[["PolicyServer"], None] | None = None,
                  stop: asyncio.Future | None = None) -> None:
        """Bind, load the policy, serve until ``stop`` resolves (or forever)."""
        self._queue = asyncio.Queue()
        loop = asyncio.get_running_loop()
        # The transport cap is above max_message_bytes so that a message a little too large gets an
        # {"error"} reply on an open connection; past the cap websockets closes it (code 1009).
        async with serve(self._handler, self.host, self.port, process_request=self._process_request,
                         compression=None, max_size=4 * self.max_message_bytes) as server:
            self.bound_port = server.sockets[0].getsockname()[1]
            log.info("listening on ws://%s:%d/ (loading the policy)", self.host, self.bound_port)
            served, metadata = await loop.run_in_executor(self._executor, self._load)
            self.metadata = {**metadata, "max_message_bytes": self.max_message_bytes, "max_batch": self.max_batch,
                             "max_wait_ms": self.max_wait_s * 1e3}
            self.served = served
            batcher = asyncio.create_task(self._batcher())
            log.info("ready: %s %s (%s) on ws://%s:%d/", metadata.get("variant"), metadata.get("benchmark"),
                     metadata.get("checkpoint_sha256", "")[:12], self.host, self.bound_port)
            if ready is not None:
                ready(self)
            try:
                await (stop if stop is not None else loop.create_future())
            finally:
                batcher.cancel()
        self._executor.shutdown(wait=False)


def load_served(checkpoint: str | Path, action_space: str = "osc_pose", device: str = "cpu",
                variant: str | None = None, benchmark: str | None = None) -> tuple[ServedPolicy, dict[str, Any]]:
    """Build the policy for a checkpoint and the metadata the server sends."""
    from lada.policy import load_policy
    served = ServedPolicy(load_policy(checkpoint, action_space, device))
    return served, policy_metadata(checkpoint, served, variant, benchmark)


def serve_checkpoint(checkpoint: str | Path, host: str = "127.0.0.1", port: int = 8000, device: str = "cpu",
                     action_space: str = "osc_pose", variant: str | None = None, benchmark: str | None = None,
                     max_batch: int = 8, max_wait_ms: float = 5.0, max_message_bytes: int = 16 << 20) -> None:
    """Serve until SIGINT/SIGTERM (``lada serve-policy``)."""
    server = PolicyServer(lambda: load_served(checkpoint, action_space, device, variant, benchmark), host, port,
                          max_batch, max_wait_ms, max_message_bytes)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = loop.create_future()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, lambda: stop.done() or stop.set_result(None))
        await server.run(stop=stop)

    asyncio.run(main())
