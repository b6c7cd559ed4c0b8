"""The optional observation inputs of a LaDA model (``ModelConfig.inputs``; off by default).

The paper's policy reads (V_t, L_t): one agentview frame and the instruction, ``inputs =
("image",)``. A model may also read

* ``wrist_image``: the wrist camera's frame, through the agentview's image trunk (shared, frozen
  with it: the feature cache holds both cameras' trunk features) and a projection head of its own
  of the agentview head's kind (a :class:`lada.spatial.SpatialProjection` with ``image_pool:
  spatial``, a copy of the timm tower's pooled head otherwise; a model of one piece, an OpenCLIP
  ResNet or ViT, runs its whole tower and a Linear (E, E) of its own);
* ``state``: the robot state (``state_dim`` = 8: eef position 3, eef axis-angle 3, finger qpos 2,
  lada.sim.scene_env.robot_state), standardised with the training split's statistics
  (lada.train.normalize.StateNormalizer), through ``state_proj``: Linear (state_dim, E).

Both features are added to the agentview feature before FiLM (:func:`add_inputs`, called by
``LadaModel.embed_obs``). Their heads are new: never frozen by ``freeze``, kept frozen (at their
zero start) by pretraining, which learns the action representation from (V_t, L_t) alone, and
trained by fine-tuning (lada.variants).
"""

from __future__ import annotations

import copy
from typing import Any

import torch
import torch.nn as nn

from lada.spatial import SpatialProjection

# the observation inputs a model may read; "image" (the agentview frame) is always one of them
OBS_INPUTS = ("image", "wrist_image", "state")
# the parameters of the optional inputs' heads (their names in LadaModel.state_dict())
OBS_HEAD_PREFIXES = ("wrist_head.", "state_proj.")


def check_inputs(given: Any, state_dim: Any) -> tuple[str, ...]:
    """``ModelConfig.inputs`` (a tuple, or a params list) -> the tuple in OBS_INPUTS order, so the
    order given does not matter; a bad entry or ``state_dim`` is a ValueError naming it."""
    if isinstance(given, str) or not isinstance(given, (tuple, list)):
        raise ValueError(f"inputs must be a list of input names from {OBS_INPUTS}, got {given!r}")
    for name in given:
        if name not in OBS_INPUTS:
            raise ValueError(f"inputs: unknown input {name!r}; allowed: {', '.join(OBS_INPUTS)}")
    if len(set(given)) != len(given):
        raise ValueError(f"inputs names an input twice: {list(given)}")
    if "image" not in given:
        raise ValueError(f"inputs must include 'image' (the agentview frame), got {list(given)}")
    if isinstance(state_dim, bool) or not isinstance(state_dim, int) or state_dim < 1:
        raise ValueError(f"state_dim must be an integer >= 1, got {state_dim!r}")
    return tuple(n for n in OBS_INPUTS if n in given)


def zero_last_linear(module: nn.Module) -> nn.Module:
    """Zero the weight and bias of the last Linear in ``module``: its output starts at zero."""
    last = [m for m in module.modules() if isinstance(m, nn.Linear)][-1]
    nn.init.zeros_(last.weight)
    if last.bias is not None:
        nn.init.zeros_(last.bias)
    return module


def build_heads(model: Any, clip: nn.Module, embed_dim: int) -> None:
    """Give ``model`` (a LadaModel being built) the heads of the inputs its config names:
    ``wrist_head`` and ``state_proj``, each starting at zero."""
    cfg = model.cfg
    if "wrist_image" in cfg.inputs:
        agent = clip.visual.head if model.towers is not None else None
        if agent is None:
            head: nn.Module = nn.Linear(embed_dim, embed_dim)
        elif isinstance(agent, SpatialProjection):      # a fresh one of the same shape
            head = SpatialProjection(agent.channels, agent.grid, embed_dim)
        else:
            head = copy.deepcopy(agent)
        model.wrist_head = zero_last_linear(head)
    if "state" in cfg.inputs:
        model.state_proj = zero_last_linear(nn.Linear(cfg.state_dim, embed_dim))


def wrist_features(model: Any, x: torch.Tensor) -> torch.Tensor:
    """The wrist camera's uint8 frames (B, H, W, 3) or their cached trunk features (B, F) -> (B, E)."""
    if "wrist_image" not in model.cfg.inputs:
        raise ValueError("this model does not read wrist_image (ModelConfig.inputs)")
    if model.towers is None:                    # one piece: the whole shared tower, then the head
        if x.dtype != torch.uint8:
            raise ValueError(f"{model.cfg.clip_model}: wrist frames must be uint8 (B, H, W, 3) "
                             f"(no trunk feature cache for a model of one piece), got {x.dtype}")
        return model.wrist_head(model.encode_image(model.preprocess(x)))
    if x.dtype == torch.uint8:
        return model.wrist_head(model.clip.visual.trunk(model.preprocess(x)))
    return model.wrist_head(model._cached(x, "wrist_image"))


def add_inputs(model: Any, v: torch.Tensor, wrist: torch.Tensor | None, state: torch.Tensor | None,
               use: tuple[str, ...]) -> torch.Tensor:
    """The agentview feature v (B, E) plus the features of the inputs in ``use`` -> (B, E).

    Summed, not concatenated: the feature keeps its width E, so ``fuse`` (image_norm, FiLM) and the
    adapter stay as they are and a pretraining checkpoint's weights fit unchanged; and with the
    wrist head's last Linear and ``state_proj`` starting at zero the sum is exactly v, so the model
    starts as the image-only one and fine-tuning learns what the new inputs add (the idea of
    FiLM's zero start)."""
    unknown = [n for n in use if n not in model.cfg.inputs]
    if unknown:
        raise ValueError(f"this model does not read {unknown} (its inputs: {list(model.cfg.inputs)})")
    if "wrist_image" in use:
        if wrist is None:
            raise ValueError("the model reads wrist_image (ModelConfig.inputs) and no wrist frame was given")
        v = v + wrist_features(model, wrist)
    if "state" in use:
        if state is None:
            raise ValueError("the model reads state (ModelConfig.inputs) and no robot state was given")
        if state.ndim != 2 or state.shape[1] != model.cfg.state_dim:
            raise ValueError(f"state must be (B, {model.cfg.state_dim}), got {tuple(state.shape)}")
        v = v + model.state_proj(state.to(device=model._mean.device, dtype=model._mean.dtype))
    return v
