"""In-memory datasets with the item dicts of lada.data.frames, for the training tests.

Not a conftest (the lead owns tests/conftest.py): imported by tests/test_train.py and friends.
The image encodes the action (a bright square whose position and colour follow the translation
direction and gripper), so a model can learn the primitives from pixels.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from lada.primitives import PrimitiveSpec, decompose, describe

# six prototype translations (axes6 directions at ~1 cm), rotations and gripper states
_DIRS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float32)
INSTRUCTIONS = ["pick up the red block", "open the drawer", "put the bowl on the plate"]


def _make_actions(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    d = rng.integers(0, 6, n)
    grip = rng.integers(0, 2, n).astype(np.float32)
    act = np.zeros((n, 7), dtype=np.float32)
    act[:, :3] = _DIRS[d] * rng.uniform(0.008, 0.012, (n, 1))
    act[:, 5] = np.where(d % 2 == 0, 0.1, 0.0) * rng.uniform(0.9, 1.1, n)      # yaw on even dirs
    act[:, 6] = grip
    return act, d


def _render(d: np.ndarray, grip: np.ndarray, size: int, rng: np.random.Generator) -> np.ndarray:
    """(n,) direction ids, (n,) gripper -> (n, size, size, 3) uint8."""
    n = len(d)
    img = rng.integers(0, 40, (n, size, size, 3)).astype(np.uint8)
    cell = size // 3
    ys = (d // 3) * cell + cell // 4
    xs = (d % 3) * cell + cell // 4
    yy, xx = np.mgrid[:size, :size]
    inside = ((yy[None] >= ys[:, None, None]) & (yy[None] < ys[:, None, None] + cell // 2)
              & (xx[None] >= xs[:, None, None]) & (xx[None] < xs[:, None, None] + cell // 2))
    colour = np.where(grip[:, None] > 0.5, [[250, 40, 40]], [[40, 250, 40]]).astype(np.uint8)
    img[inside] = np.repeat(colour, inside.reshape(n, -1).sum(1), axis=0)
    return img


class PretrainItems(Dataset):
    """Items {image, instruction, description, translation, rotation, gripper, action, prev_gripper}."""

    def __init__(self, n: int = 64, size: int = 64, seed: int = 0, spec: PrimitiveSpec | None = None) -> None:
        rng = np.random.default_rng(seed)
        spec = spec or PrimitiveSpec()
        self.actions, d = _make_actions(rng, n)
        self.images = _render(d, self.actions[:, 6], size, rng)
        p = decompose(self.actions, spec)
        self.ids = {k: np.asarray(getattr(p, k), dtype=np.int64) for k in ("translation", "rotation", "gripper")}
        self.descriptions = describe(p, spec)
        self.instructions = [INSTRUCTIONS[i] for i in rng.integers(0, len(INSTRUCTIONS), n)]
        self.prev = np.where(rng.random(n) < 0.2, 1 - self.actions[:, 6], self.actions[:, 6]).astype(np.float32)

    def __len__(self) -> int:
        return len(self.actions)

    def __getitem__(self, i: int) -> dict:
        return {"image": torch.from_numpy(self.images[i]), "instruction": self.instructions[i],
                "description": self.descriptions[i],
                **{k: torch.tensor(v[i]) for k, v in self.ids.items()},
                "action": torch.from_numpy(self.actions[i]), "prev_gripper": torch.tensor(self.prev[i])}


class FinetuneItems(Dataset):
    """Items {image, instruction, actions (K, 7), mask (K,), prev_gripper}: the chunk repeats the
    frame's action with small noise; the last item's chunk is partly masked (episode end)."""

    def __init__(self, n: int = 64, size: int = 64, chunk: int = 4, seed: int = 0, nan_at: int | None = None) -> None:
        rng = np.random.default_rng(seed)
        act, d = _make_actions(rng, n)
        self.images = _render(d, act[:, 6], size, rng)
        noise = rng.normal(0, 0.0005, (n, chunk, 7)).astype(np.float32)
        noise[..., 6] = 0
        self.chunks = act[:, None, :] + noise
        self.mask = np.ones((n, chunk), dtype=bool)
        self.mask[-1, chunk // 2:] = False
        if nan_at is not None:
            self.chunks[nan_at, 0, 0] = np.nan
        self.instructions = [INSTRUCTIONS[i] for i in rng.integers(0, len(INSTRUCTIONS), n)]
        self.prev = np.where(rng.random(n) < 0.2, 1 - act[:, 6], act[:, 6]).astype(np.float32)

    def __len__(self) -> int:
        return len(self.chunks)

    def __getitem__(self, i: int) -> dict:
        return {"image": torch.from_numpy(self.images[i]), "instruction": self.instructions[i],
                "actions": torch.from_numpy(self.chunks[i]), "mask": torch.from_numpy(self.mask[i]),
                "prev_gripper": torch.tensor(self.prev[i])}


def write_frames(directory, episodes: int = 6, steps: int = 8, size: int = 32, seed: int = 0,
                 spec: PrimitiveSpec | None = None, wrist: bool = False, state: bool = False) -> None:
    """A labelled frames directory (lada.data.frames.LABELLED_SCHEMA, one row group per 2
    episodes) with its stats.json: the on-disk form the training datasets read. ``wrist``: a
    wrist_image column (the frame mirrored, with its own noise), ``state``: an 8-D state column
    (offset per dimension, so its statistics are not 0/1); both null otherwise."""
    import io
    import json
    from pathlib import Path

    import pyarrow as pa
    import pyarrow.parquet as pq
    from PIL import Image

    from lada.data.frames import LABELLED_SCHEMA
    from lada.train.normalize import compute_stats

    spec = spec or PrimitiveSpec()
    rng = np.random.default_rng(seed)
    n = episodes * steps
    act, d = _make_actions(rng, n)
    imgs = _render(d, act[:, 6], size, rng)
    p = decompose(act, spec)

    def png(a: np.ndarray) -> bytes:
        buf = io.BytesIO()
        Image.fromarray(a).save(buf, format="PNG")
        return buf.getvalue()

    wrists = [png(np.ascontiguousarray(im[:, ::-1] ^ rng.integers(0, 32, im.shape, dtype=np.uint8)))
              for im in imgs] if wrist else [None] * n
    states = list((rng.normal(0, 0.1, (n, 8)) + np.arange(8)).astype(np.float32)) if state else [None] * n
    step = np.tile(np.arange(steps), episodes)
    cols = {
        "dataset": ["fixture"] * n, "episode_id": [f"ep{i // steps:03d}" for i in range(n)],
        "step": step.astype(np.int32), "is_first": step == 0, "is_last": step == steps - 1,
        "instruction": [INSTRUCTIONS[(i // steps) % len(INSTRUCTIONS)] for i in range(n)],
        "image": [png(im) for im in imgs], "wrist_image": wrists, "state": states,
        "action": list(act), "raw_action": list(act),
        "translation": p.translation, "rotation": p.rotation, "gripper": p.gripper,
        "description": describe(p, spec),
    }
    table = pa.Table.from_pydict(cols, schema=LABELLED_SCHEMA)
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, out / "part-00000.parquet", row_group_size=2 * steps)
    (out / "stats.json").write_text(json.dumps(compute_stats(act)))


def random_obs_checkpoint(path, inputs=("image", "wrist_image", "state"), chunk: int = 4, seed: int = 0,
                          objective: str = "l1"):
    """A fine-tuning checkpoint of a randomly initialised tiny model reading ``inputs``, with its
    wrist head and state projection drawn at random too (not their zero start, so the answers
    depend on every input), and action / state statistics: a policy in a second, no training.
    ``objective``: "l1" (LaDA) or "clip_rt" (CLIP-RT*, with a vocabulary fitted to the synthetic
    actions). Returns ``path``."""
    from lada.model import OBS_HEAD_PREFIXES, LadaModel
    from lada.train import FinetuneConfig
    from lada.train import checkpoint as C
    from lada.train.normalize import compute_stats

    cfg = FinetuneConfig(objective=objective, model={"chunk": chunk, "inputs": list(inputs)})
    torch.manual_seed(seed)
    model = LadaModel(cfg.model, cfg.spec())
    with torch.no_grad():
        for name, prm in model.named_parameters():
            if name.startswith(OBS_HEAD_PREFIXES):
                prm.normal_(0.0, 0.05)
    rng = np.random.default_rng(seed)
    act, _ = _make_actions(rng, 64)
    ck = {"kind": "finetune", "config": cfg.to_dict(), "model": model.state_dict(), "step": 0,
          "primitive_spec": cfg.spec().to_dict(), "action_stats": compute_stats(act), "normalization": "q01_q99",
          "objective_name": objective}
    if objective == "clip_rt":
        from lada.baselines.clip_rt import fit_vocabulary
        ck["clip_rt_vocabulary"] = fit_vocabulary(act).to_dict()
    if "state" in inputs:
        ck["state_stats"] = {"mean": [0.1 * i for i in range(8)], "std": [0.05 + 0.01 * i for i in range(8)]}
    C.save(path, ck)
    return Path(path)


def tiny_l1_checkpoint(directory, chunk: int = 4):
    """A two-step L1 fine-tune on the synthetic items: the smallest real policy checkpoint, for the
    tests that drive `lada eval` and the stages after it. Returns its ``model.pt``."""
    from lada.train import FinetuneConfig, finetune

    torch.set_num_threads(1)
    finetune(FinetuneConfig(objective="l1", model={"chunk": chunk}, batch_size=8, steps=2, eval_every=100,
                            eval_batches=1, checkpoint_every=100, optim={"warmup_steps": 1}),
             directory, train_data=FinetuneItems(16, chunk=chunk), heldout_data=FinetuneItems(8, chunk=chunk, seed=1))
    return Path(directory) / "model.pt"


def record_finetune_objectives(monkeypatch) -> list:
    """Every FinetuneObjective that ``finetune`` builds from now on, in a list (the trained model
    is ``made[0].model``): tests compare a checkpoint's rebuilt policy with the writer."""
    from lada.train import finetuning
    made: list = []

    class Recording(finetuning.FinetuneObjective):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            made.append(self)

    monkeypatch.setattr(finetuning, "FinetuneObjective", Recording)
    return made
