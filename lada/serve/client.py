"""The robot-side client of ``lada serve-policy``: the same ``predict``/``reset`` as an in-process
policy (``lada.policy``), so the evaluator and a robot loop use either without change."""

from __future__ import annotations

import time
import urllib.error
import urllib.request
from typing import Any
from urllib.parse import urlsplit

import numpy as np
from websockets.sync.client import connect

from lada.serve import codec
from lada.serve.codec import IMAGE_KEY, PROMPT_KEY, STATE_KEY, WRIST_IMAGE_KEY


class PolicyServerError(RuntimeError):
    """The server answered a request with ``{"error": ...}``."""


def healthz_url(url: str) -> str:
    parts = urlsplit(url)
    scheme = "https" if parts.scheme == "wss" else "http"
    return f"{scheme}://{parts.netloc}/healthz"


def wait_ready(url: str, timeout_s: float = 120.0, poll_s: float = 0.2) -> None:
    """Block until ``GET /healthz`` on the server of ``url`` answers 200 (TimeoutError after ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    while time.monotonic() < deadline:
        try:
            with opener.open(healthz_url(url), timeout=2.0) as r:
                if r.status == 200:
                    return
        except urllib.error.HTTPError as e:
            last = f"HTTP {e.code}"
        except (urllib.error.URLError, OSError) as e:
            last = str(e)
        time.sleep(poll_s)
    raise TimeoutError(f"policy server {url} not ready after {timeout_s:.0f} s ({last})")


class PolicyClient:
    """``PolicyClient("ws://gpu-box:8000")``: ``predict(image, instruction) -> (K, 7)`` float32.

    Connects on construction and reads the server's metadata (``self.metadata``: checkpoint hash,
    action space and units, chunk). ``reset()`` clears this connection's policy state on the server
    (CLIP-RT* remembers its last gripper command). Not thread-safe: one client per thread/process."""

    def __init__(self, url: str, timeout_s: float = 60.0, open_timeout_s: float = 30.0) -> None:
        self.url, self.timeout_s = url, timeout_s
        self._ws = connect(url, compression=None, max_size=None, open_timeout=open_timeout_s, proxy=None)
        self.metadata: dict[str, Any] = codec.unpackb(self._ws.recv(timeout=timeout_s))
        self.chunk = int(self.metadata.get("chunk", 0)) or None
        # what the served policy reads: the evaluator passes the wrist frame and state by it
        self.inputs: tuple[str, ...] = tuple(self.metadata.get("inputs") or ("image",))
        self.last_timing: dict[str, float] = {}

    def _call(self, msg: dict[str, Any]) -> dict[str, Any]:
        self._ws.send(codec.packb(msg))
        raw = self._ws.recv(timeout=self.timeout_s)
        if isinstance(raw, str):                    # openpi's server sends a traceback as text on a crash
            raise PolicyServerError(raw.strip().splitlines()[-1] if raw.strip() else "server error")
        reply = codec.unpackb(raw)
        if isinstance(reply, dict) and "error" in reply:
            raise PolicyServerError(str(reply["error"]))
        return reply

    def predict(self, image: np.ndarray, instruction: str, wrist_image: np.ndarray | None = None,
                state: np.ndarray | None = None) -> np.ndarray:
        """(H, W, 3) uint8 RGB, str -> (K, 7) float32 actions in the server's ``action_space`` units.
        ``wrist_image`` (H, W, 3) uint8 and ``state`` (D,) float are sent when given (openpi's
        ``observation/wrist_image``, ``observation/state``); the server needs them where its
        policy reads them (``inputs``)."""
        msg: dict[str, Any] = {}
        for key, arr in ((IMAGE_KEY, image), (WRIST_IMAGE_KEY, wrist_image)):
            if arr is None and key == WRIST_IMAGE_KEY:
                continue
            img = np.asarray(arr)
            if img.dtype != np.uint8 or img.ndim != 3 or img.shape[-1] != 3:
                raise ValueError(f"{'image' if key == IMAGE_KEY else 'wrist_image'} must be uint8 (H, W, 3), "
                                 f"got {img.dtype} {img.shape}")
            msg[key] = np.ascontiguousarray(img)
        if state is not None:
            msg[STATE_KEY] = np.ascontiguousarray(np.asarray(state, dtype=np.float32))
        reply = self._call({**msg, PROMPT_KEY: str(instruction)})
        self.last_timing = dict(reply.get("server_timing") or {})
        return np.array(reply["actions"], dtype=np.float32)

    def reset(self) -> None:
        """Clear this connection's policy state on the server (a new episode)."""
        self._call({"reset": True})

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"PolicyClient({self.url!r}, sha256={str(self.metadata.get('checkpoint_sha256'))[:12]})"


class PolicyClientFactory:
    """Picklable zero-argument factory for ``lada.sim.rollout.evaluate``: each worker process opens
    its own connection to the server."""

    def __init__(self, url: str, timeout_s: float = 60.0) -> None:
        self.url, self.timeout_s = url, timeout_s

    def __call__(self) -> PolicyClient:
        return PolicyClient(self.url, self.timeout_s)

    def inputs(self) -> tuple[str, ...]:
        """What the served policy reads (the server's metadata): the evaluator renders the wrist
        camera for a policy that reads it (lada.sim.episode.factory_inputs)."""
        return tuple(server_metadata(self.url, self.timeout_s).get("inputs") or ("image",))

    def identity(self) -> str:
        """The evaluator's resume key (``lada.sim.rollout.policy_identity``): the served checkpoint's
        sha256 and action space, read from the server's metadata."""
        meta = server_metadata(self.url, self.timeout_s)
        return f"policy server checkpoint sha256:{meta.get('checkpoint_sha256')}|action_space={meta.get('action_space')}"

    def __repr__(self) -> str:
        return f"PolicyClientFactory({self.url!r})"


def server_metadata(url: str, timeout_s: float = 30.0) -> dict[str, Any]:
    """The metadata a server sends on connect (one short connection)."""
    with PolicyClient(url, timeout_s, timeout_s) as c:
        return dict(c.metadata)
