"""The LaDA network (paper §3.3–3.4): OpenCLIP encoders, FiLM fusion, the MLP adapter giving the
action embedding A, the primitive heads of L_IL and the MLP action head of fine-tuning.

    v = f_v(V)  (B, E)      l = f_l(L)  (B, E)          CLIP image / instruction features
    A = MLP(FiLM(v, l))     (B, E)                        the action embedding (same space as text)
    P = f_l(D(p))           (B, E)                        primitive descriptions, same text encoder
    heads(A) -> {translation (B, n_t), rotation (B, n_r), gripper (B, 2)}
    action_head(A) -> (B, K, 7)                           normalised canonical actions

``clip_model`` is any OpenCLIP model name; ours are registered from ``lada/model_configs/``:
``lada-effnet-minilm`` (the default profile's: an ImageNet EfficientNet-Lite0 image tower at 128 px
and the all-MiniLM-L6-v2 sentence encoder, both from registry wheels, :mod:`lada.towers`),
``lada-tiny-rn`` (a 64-px CLIP ModifiedResNet + 2-layer text transformer, random init) and
``lada-tiny`` (a 96-px ViT). ``pretrained`` is ``"wheels"`` (the shipped tower weights of a model
named in ``lada.towers.TOWERS``), an OpenCLIP tag or a local checkpoint path, or null (random
init); nothing is downloaded unless a tag is asked for.

``inputs`` (default ``("image",)``, the paper's (V_t, L_t)) may add the wrist camera's frame and
the robot state, summed into the image feature before FiLM (:mod:`lada.obs_inputs`).

``freeze: towers`` freezes the two pretrained trunks (the timm network and the BERT encoder) and
keeps their linear projections trainable: a frozen trunk's output is a pure function of the
frame or string, so training reads it from a feature cache (``lada features``, see
:meth:`LadaModel.trunk_image_features`) and a step costs only projections, FiLM, adapter and heads.
Frozen trunks stay in eval mode (BatchNorm statistics and dropout of the pretrained networks are
never trained), so a cached feature equals the live one at evaluation.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from lada import obs_inputs
from lada.obs_inputs import OBS_HEAD_PREFIXES, OBS_INPUTS  # noqa: F401  (re-exported)
from lada.primitives import PrimitiveSpec
from lada.spatial import SpatialProjection  # noqa: F401  (re-exported: lada.model.SpatialProjection)

_CONFIG_DIR = Path(__file__).parent / "model_configs"
FREEZE_CHOICES = ("none", "vision", "text", "all", "towers")
IMAGE_POOLS = ("avg", "spatial")
OPENAI_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_STD = (0.26862954, 0.26130258, 0.27577711)


def open_clip_module():
    """open_clip with this package's model configs (``lada/model_configs/*.json``) registered."""
    import open_clip

    ours = {f.stem for f in _CONFIG_DIR.glob("*.json")}
    if not ours <= set(open_clip.list_models()):
        open_clip.add_model_config(_CONFIG_DIR)
    return open_clip


@dataclass(frozen=True)
class ModelConfig:
    clip_model: str = "lada-tiny-rn"
    pretrained: str | None = None      # "wheels" (lada.towers), OpenCLIP tag or local checkpoint path
    hidden_dim: int = 512              # MLP adapter and action head width
    chunk: int = 8                     # K actions predicted per query
    freeze: str = "none"               # none | vision | text | all (both encoders) | towers (both trunks)
    image_pool: str = "avg"            # avg: the trunk's global pool | spatial: SpatialProjection
                                       # of its last block's map (timm towers only)
    inputs: tuple[str, ...] = ("image",)   # observation inputs: image (required), wrist_image, state
    state_dim: int = 8                 # robot state length: eef pos 3, eef axis-angle 3, finger qpos 2

    def __post_init__(self) -> None:
        object.__setattr__(self, "inputs", obs_inputs.check_inputs(self.inputs, self.state_dim))
        if self.freeze not in FREEZE_CHOICES:
            raise ValueError(f"freeze must be one of {FREEZE_CHOICES}, got {self.freeze!r}")
        if self.image_pool not in IMAGE_POOLS:
            raise ValueError(f"image_pool must be one of {IMAGE_POOLS}, got {self.image_pool!r}")
        if self.hidden_dim < 1 or self.chunk < 1:
            raise ValueError(f"hidden_dim and chunk must be >= 1, got {self.hidden_dim}, {self.chunk}")
        if self.pretrained and not Path(self.pretrained).exists() and "/" in self.pretrained:
            raise ValueError(f"pretrained checkpoint not found: {self.pretrained}")
        from lada.towers import TOWERS
        if self.pretrained == "wheels" and self.clip_model not in TOWERS:
            raise ValueError(f"pretrained: wheels needs a model with shipped tower weights "
                             f"({', '.join(TOWERS)}), got clip_model {self.clip_model!r}")
        if self.freeze == "towers" and self.clip_model not in TOWERS:
            raise ValueError(f"freeze: towers needs a timm + HF tower model ({', '.join(TOWERS)}), "
                             f"got clip_model {self.clip_model!r}")
        if self.image_pool == "spatial" and self.clip_model not in TOWERS:
            raise ValueError(f"image_pool: spatial needs a timm tower model ({', '.join(TOWERS)}), "
                             f"got clip_model {self.clip_model!r}")

    @classmethod
    def from_params(cls, d: dict[str, Any] | None) -> "ModelConfig":
        d = dict(d or {})
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown model params {sorted(unknown)}")
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["inputs"] = list(self.inputs)        # plain types in checkpoints; from_params takes the list back
        return d


class FiLM(nn.Module):
    """Feature-wise linear modulation of the image feature by the instruction feature:
    ``v * (1 + γ(l)) + β(l)``; γ, β start at zero so FiLM starts as the identity."""

    def __init__(self, dim: int, cond_dim: int) -> None:
        super().__init__()
        self.proj = nn.Linear(cond_dim, 2 * dim)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, v: torch.Tensor, l: torch.Tensor) -> torch.Tensor:   # (B, D), (B, C) -> (B, D)
        gamma, beta = self.proj(l).chunk(2, dim=-1)
        return v * (1 + gamma) + beta


def mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inp, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                         nn.Linear(hidden, out))


class _NoRandomInitNotice(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "No pretrained weights loaded" not in record.getMessage()


@contextlib.contextmanager
def _quiet_random_init(quiet: bool):
    """Drop OpenCLIP's "Model initialized randomly" warning while the model is built (when the
    caller loads the weights from one of our checkpoints right after, the warning is false)."""
    if not quiet:
        yield
        return
    log, f = logging.getLogger("open_clip.factory"), _NoRandomInitNotice()
    log.addFilter(f)
    try:
        yield
    finally:
        log.removeFilter(f)


class LadaModel(nn.Module):
    def __init__(self, cfg: ModelConfig | None = None, spec: PrimitiveSpec | None = None,
                 weights_follow: bool = False) -> None:
        """``weights_follow``: the caller loads the weights from a checkpoint next, so OpenCLIP's
        notice that the model starts from random weights is not printed."""
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        self.spec = spec = spec or PrimitiveSpec()
        oc = open_clip_module()
        from lada import towers
        self.towers = towers.TOWERS.get(cfg.clip_model)     # None: an OpenCLIP model of one piece
        if self.towers is not None:
            clip, tokenizer = self._build_towers(oc, cfg, weights_follow)
        else:
            with _quiet_random_init(weights_follow and not cfg.pretrained):
                clip, _, _ = oc.create_model_and_transforms(cfg.clip_model, pretrained=cfg.pretrained)
            tokenizer = oc.get_tokenizer(cfg.clip_model)
        self.clip = clip
        if cfg.image_pool == "spatial":
            self._spatial_head(clip, int(oc.get_model_config(cfg.clip_model)["embed_dim"]))
        # A convolutional image tower (the default profile's ModifiedResNet) runs in NHWC: on this
        # CPU oneDNN's convolutions are faster in it (a pretraining step 1.24x, fine-tuning 1.03x at
        # one thread, benchmarks/train.py --step-options). Short runs give the NCHW numbers bit for
        # bit (tests/test_model.py), but a full pretraining did not (docs/measurements.md), so
        # results moved with it. A ViT keeps NCHW: its one convolution is the patch embedding.
        from open_clip.modified_resnet import ModifiedResNet

        self._channels_last = isinstance(clip.visual, ModifiedResNet)
        if self._channels_last:
            clip.visual.to(memory_format=torch.channels_last)
        self._tokenizer = tokenizer
        self._token_cache: dict[str, torch.Tensor] = {}        # see tokenize()
        self._pooled_text: dict[str, torch.Tensor] = {}        # see embed_texts()
        size = clip.visual.image_size
        self.image_size = int(size[0] if isinstance(size, (tuple, list)) else size)
        mean = getattr(clip.visual, "image_mean", None) or OPENAI_MEAN
        std = getattr(clip.visual, "image_std", None) or OPENAI_STD
        self.register_buffer("_mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        e = self.embed_dim = int(oc.get_model_config(cfg.clip_model)["embed_dim"])
        self.image_norm = nn.BatchNorm1d(e, affine=False)   # see fuse()
        self.film = FiLM(e, e)
        self.adapter = mlp(e, cfg.hidden_dim, e)
        self.heads_norm = nn.BatchNorm1d(e, affine=False)   # see primitive_logits()
        self.heads = nn.ModuleDict({n: nn.Linear(e, k) for n, k in spec.sizes().items()})
        self.action_norm = nn.BatchNorm1d(e, affine=False)  # see predict_actions()
        self.action_head = mlp(e, cfg.hidden_dim, cfg.chunk * 7)
        obs_inputs.build_heads(self, clip, e)    # last: other weights draw as an image-only model's
        self._freeze(cfg.freeze)

    @staticmethod
    def _build_towers(oc: Any, cfg: ModelConfig, weights_follow: bool) -> tuple[nn.Module, Any]:
        """A timm image tower + HF text tower model of ours (lada.towers): placeholders resolved to
        the unpacked weights; with ``pretrained: wheels`` the image trunk takes the remapped
        ImageNet state dict and the text encoder MiniLM's weights (else both start at random)."""
        from open_clip.tokenizer import HFTokenizer
        from lada import towers
        base = oc.get_model_config(cfg.clip_model)
        over = towers.build_overrides(base)
        wheels = cfg.pretrained == "wheels" and not weights_follow
        pre = towers.PREPROCESS.get(cfg.clip_model)
        # OpenCLIP says the model starts at random: false when the trunk's ImageNet weights or a
        # checkpoint's are loaded right after
        with towers.quiet_transformers(), _quiet_random_init(weights_follow or wheels):
            clip = oc.create_model(cfg.clip_model, pretrained=None, pretrained_text=wheels,
                                   force_preprocess_cfg=pre, **over)
        if wheels:
            sd = {k: v for k, v in towers.lite0_state_dict().items() if not k.startswith("classifier.")}
            clip.visual.trunk.load_state_dict(sd, strict=True)
        text = over.get("text_cfg", base["text_cfg"])
        tok = HFTokenizer(text["hf_tokenizer_name"], context_length=text["context_length"])
        return clip, tok

    @staticmethod
    def _spatial_head(clip: nn.Module, embed_dim: int) -> None:
        """Cut the timm trunk after its last block (no 1x1 head convolution, no pooling: the map
        (B, C, h, w), C = 320 for Lite0, h = w = image_size / 32) and put a SpatialProjection in
        place of the pooled feature's Linear. The head convolution's 1280 channels would make a
        cached frame 4x larger (80 KB at 4x4), and the trainable 1x1 reduction takes its place."""
        trunk = clip.visual.trunk
        if not all(hasattr(trunk, a) for a in ("conv_head", "bn2", "blocks")):
            raise ValueError(f"image_pool: spatial needs an EfficientNet-style timm trunk, got {type(trunk).__name__}")
        trunk.conv_head, trunk.bn2 = nn.Identity(), nn.Identity()
        trunk.reset_classifier(0, global_pool="")
        size = clip.visual.image_size
        with torch.no_grad():
            was = trunk.training
            trunk.eval()
            c, h, w = trunk(torch.zeros(1, 3, *size)).shape[1:]
            trunk.train(was)
        clip.visual.head = SpatialProjection(int(c), (int(h), int(w)), embed_dim)

    def _freeze(self, what: str) -> None:
        vision = what in ("vision", "all")
        text = what in ("text", "all")
        trunks = ("visual.trunk.", "text.transformer.") if what == "towers" else ()
        for name, p in self.clip.named_parameters():
            if (vision and name.startswith("visual.")) or (text and not name.startswith("visual.")) \
                    or name.startswith(trunks):
                p.requires_grad_(False)

    def frozen_trunks(self) -> dict[str, nn.Module]:
        """The pretrained trunks whose parameters are all frozen: {"image": ..., "text": ...}."""
        if self.towers is None:
            return {}
        parts = {"image": self.clip.visual.trunk, "text": self.clip.text.transformer}
        # each trunk's parameter list, kept while the trunk is the same module: walking both towers'
        # modules cost ~0.6 ms against 0.03 (python benchmarks/inference.py), and every training
        # step asks at least twice (embed_texts, train)
        memo = self.__dict__.setdefault("_trunk_params", {})
        for k, m in parts.items():
            if k not in memo or memo[k][0] is not m:
                memo[k] = (m, tuple(m.parameters()))
        return {k: m for k, m in parts.items() if not any(p.requires_grad for p in memo[k][1])}

    def tower_info(self) -> dict[str, Any]:
        """What a checkpoint records of the towers: model name, start weights and their sha256."""
        from lada.towers import describe
        info = describe(self.cfg.clip_model, self.cfg.pretrained)
        return {**info, "freeze": self.cfg.freeze, "frozen_trunks": sorted(self.frozen_trunks())}

    def train(self, mode: bool = True) -> "LadaModel":
        """As ``nn.Module.train``, but frozen pretrained trunks stay in eval mode: their BatchNorm
        statistics and dropout are the pretrained network's, and a cached feature (computed in eval
        mode) must equal what the live trunk gives."""
        super().train(mode)
        for m in self.frozen_trunks().values():
            m.eval()
        return self

    # ---- inputs -------------------------------------------------------------------------------
    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (B, H, W, 3) -> float (B, 3, S, S), resized and CLIP-normalised."""
        if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be uint8 (B, H, W, 3), got {images.dtype} {tuple(images.shape)}")
        x = images.permute(0, 3, 1, 2).to(self._mean.dtype).div_(255.0)   # the model's dtype
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear",
                              antialias=True, align_corners=False)
        return (x - self._mean) / self._std

    def tokenize(self, texts: list[str]) -> torch.Tensor:
        """list of B strings -> (B, L) long token ids on the model's device.

        Training re-tokenises the same few instructions and primitive descriptions every step
        (CLIP-RT*: its 50 phrases), ~20 ms a step in the BPE tokenizer, so rows are cached per
        string (bounded: cleared past 65536 strings)."""
        cache = self._token_cache
        if not texts:
            return self._tokenizer([]).to(self._mean.device)
        todo = list(dict.fromkeys(t for t in texts if t not in cache))
        if todo:
            if len(cache) + len(todo) > 65536:
                cache.clear()
            cache.update(zip(todo, self._tokenizer(todo)))
        return torch.stack([cache[t] for t in texts]).to(self._mean.device)

    # ---- features -----------------------------------------------------------------------------
    def encode_image(self, pixels: torch.Tensor) -> torch.Tensor:          # (B, 3, S, S) -> (B, E)
        if self._channels_last:
            pixels = pixels.contiguous(memory_format=torch.channels_last)
        return self.clip.encode_image(pixels)

    @torch.no_grad()
    def trunk_image_features(self, pixels: torch.Tensor) -> torch.Tensor:  # (B, 3, S, S) -> (B, F)
        """The image trunk's output before the projection, flattened: what the feature cache stores
        (``lada features``): the pooled vector, or with ``image_pool: spatial`` the (C, h, w) map
        as C*h*w. Only for a frozen trunk, whose output is a function of the frame."""
        if "image" not in self.frozen_trunks():
            raise ValueError("trunk_image_features needs a frozen image trunk (model.freeze: towers)")
        was = self.clip.visual.trunk.training
        self.clip.visual.trunk.eval()
        try:
            return self.clip.visual.trunk(pixels).flatten(1)
        finally:
            self.clip.visual.trunk.train(was)

    @property
    def trunk_feature_dim(self) -> int | None:
        """F of :meth:`trunk_image_features` (None for a model of one piece)."""
        if self.towers is None:
            return None
        head = self.clip.visual.head
        if isinstance(head, SpatialProjection):
            return head.channels * head.grid[0] * head.grid[1]
        return int(self.clip.visual.trunk.num_features)

    def image_features(self, x: torch.Tensor) -> torch.Tensor:
        """uint8 frames (B, H, W, 3) or cached trunk features float (B, F) -> (B, E).

        The two are the same function of a frame when the image trunk is frozen: the cache holds
        ``trunk_image_features(preprocess(frame))`` and only the projection head runs here."""
        if x.dtype == torch.uint8:
            return self.encode_image(self.preprocess(x))
        return self.clip.visual.head(self._cached(x, "image"))

    def _cached(self, x: torch.Tensor, what: str) -> torch.Tensor:
        """Cached trunk features (B, F), checked, in the model's dtype."""
        if x.ndim != 2 or self.towers is None or x.shape[1] != self.trunk_feature_dim:
            raise ValueError(f"{what} features must be cached trunk features (B, {self.trunk_feature_dim}) "
                             f"of {self.cfg.clip_model}, got {x.dtype} {tuple(x.shape)}")
        return x.to(self._mean.dtype)

    def wrist_features(self, x: torch.Tensor) -> torch.Tensor:
        """Wrist uint8 frames (B, H, W, 3) or cached trunk features (B, F) -> (B, E): the shared
        image trunk, then ``wrist_head`` (lada.obs_inputs)."""
        return obs_inputs.wrist_features(self, x)

    def embed_texts(self, texts: list[str], trim: bool = False) -> torch.Tensor:   # B strings -> (B, E)
        """The text tower's features of B strings. With a frozen text trunk each distinct string's
        pooled output is computed once per process (alone, so it does not depend on what it was
        batched with) and kept: training re-reads the same few instructions and a few hundred
        primitive descriptions every step, so a step then costs only the projection."""
        if "text" not in self.frozen_trunks():
            return self.encode_text(self.tokenize(texts), trim=trim)
        memo, enc = self._pooled_text, self.clip.text
        todo = [t for t in dict.fromkeys(texts) if t not in memo]
        if todo:
            with torch.no_grad():
                was = enc.transformer.training
                enc.transformer.eval()
                try:
                    for t in todo:
                        ids = self.tokenize([t])
                        mask = (ids != enc.config.pad_token_id).long()
                        memo[t] = enc.pooler(enc.transformer(input_ids=ids, attention_mask=mask), mask)[0]
                finally:
                    enc.transformer.train(was)
        return enc.proj(torch.stack([memo[t] for t in texts]))

    def embed(self, images: torch.Tensor, texts: list[str]) -> torch.Tensor:
        """A = MLP(FiLM(f_v(V), f_l(L))) from frames or cached features, B strings -> (B, E): :meth:`embed_obs`."""
        return self.embed_obs(images, texts)

    def embed_obs(self, images: torch.Tensor, texts: list[str], wrist: torch.Tensor | None = None,
                  state: torch.Tensor | None = None, *, inputs: tuple[str, ...] | None = None) -> torch.Tensor:
        """A = MLP(FiLM(f_v(V) + g_w(W) + g_s(s), f_l(L))) -> (B, E). ``wrist``: the wrist frames,
        as ``images`` (B, H, W, 3) uint8 or cached (B, F); ``state``: (B, state_dim) standardised;
        ``inputs``: which of ``cfg.inputs`` to read (default all; pretraining: ``("image",)``), a
        missing one raises naming it. Summed, to keep E and start as the image-only model (the new
        heads start at zero): lada.obs_inputs.add_inputs."""
        v = self.image_features(images)                                     # (B, E)
        if len(self.cfg.inputs) > 1 or (inputs is not None and tuple(inputs) != ("image",)):
            v = obs_inputs.add_inputs(self, v, wrist, state, self.cfg.inputs if inputs is None else tuple(inputs))
        return self.adapter(self.fuse(v, self.embed_texts(texts)))

    def encode_text(self, tokens: torch.Tensor, trim: bool = False) -> torch.Tensor:   # (B, L) -> (B, E)
        """A batch repeats a few instructions (a default LIBERO batch of 32 holds ~8), and each
        token row's feature depends on that row alone, so every distinct row is encoded once and
        gathered back (the gradient of a repeated row sums over its copies, as before): the text
        tower's share of a fine-tuning step falls from ~9 ms to ~3 ms of ~76 ms on 2 cores.

        ``trim``: run the tower on the first ``T`` positions only, ``T`` = the batch's last
        end-of-text position + 1 (see :meth:`_encode_trimmed`); the same function, computed on
        less padding. CLIP-RT*'s 50 motion phrases end by position 12 of 32, so its text tower
        forward and backward fall from ~270 to ~120 ms a step at one thread. LaDA's paths keep
        the full context: trimming changes float rounding in the last bits (max |diff| ~2e-6 on
        the phrases), which a 3000-step training amplifies, and the committed LaDA rows are
        reproduced bit for bit only by the same arithmetic."""
        enc = self._encode_trimmed if trim and self._can_trim() else self.clip.encode_text
        uniq, inverse = torch.unique(tokens, dim=0, return_inverse=True)
        if uniq.shape[0] == tokens.shape[0]:
            return enc(tokens)
        return enc(uniq)[inverse]

    def _can_trim(self) -> bool:
        c = self.clip
        return (getattr(c, "text_pool_type", None) == "argmax" and getattr(c, "attn_mask", None) is not None
                and hasattr(c, "positional_embedding") and hasattr(c, "transformer"))

    def _encode_trimmed(self, tokens: torch.Tensor) -> torch.Tensor:       # (B, L) -> (B, E)
        """OpenCLIP's ``CLIP.encode_text`` on ``tokens[:, :T]``. Exact in real arithmetic: the
        tower is causal (``attn_mask``) and pools the end-of-text token (the largest id in a row,
        ``text_pool_type == "argmax"``), so the padding after it never reaches the pooled feature
        and receives zero gradient; LayerNorm and the MLP act per position."""
        c = self.clip
        eot = tokens.argmax(dim=-1)
        t = int(eot.max()) + 1
        cast = c.transformer.get_cast_dtype()
        x = c.token_embedding(tokens[:, :t]).to(cast) + c.positional_embedding[:t].to(cast)
        x = c.ln_final(c.transformer(x, attn_mask=c.attn_mask[:t, :t]))
        x = x[torch.arange(x.shape[0], device=x.device), eot]
        return c.text_projection(x) if isinstance(c.text_projection, nn.Linear) else x @ c.text_projection

    def encode_descriptions(self, descriptions: list[str], trim: bool = False) -> torch.Tensor:
        """(B,) strings -> (B, E). Many samples share one description, so each distinct string is
        encoded once per call and the rows are gathered back. ``trim``: see :meth:`encode_text`."""
        uniq: dict[str, int] = {}
        index = torch.tensor([uniq.setdefault(d, len(uniq)) for d in descriptions], device=self._mean.device)
        return self.embed_texts(list(uniq), trim=trim)[index]

    def fuse(self, v: torch.Tensor, l: torch.Tensor) -> torch.Tensor:
        """FiLM of the standardised image feature by the instruction feature -> (B, E).

        Frames of one scene differ in a few patches (the arm), so the image features of a randomly
        initialised tower are one large shared component plus small per-frame differences
        (measured on the tiny towers: across-batch std 0.014 against mean |v| 0.28; mean pairwise
        cosine 0.996). L2 normalisation keeps that ratio and the adapter sees nearly the same input
        for every frame: on the default data the fine-tuned L1 then stayed at the constant-median
        level (0.90x the mean-action error) for 600 steps with a ViT, a ModifiedResNet or a plain
        CNN tower alike. ``image_norm`` (BatchNorm without affine: running statistics at eval)
        removes the shared component and scales the differences to unit variance. The
        instruction feature is L2-normalised and scaled by sqrt(E) so its components are O(1),
        the scale the FiLM and adapter Linear layers are initialised for."""
        return self.film(self.image_norm(v), F.normalize(l, dim=-1) * l.shape[-1] ** 0.5)

    def action_embedding(self, pixels: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """A = MLP(FiLM(f_v(V), f_l(L))): (B, 3, S, S), (B, L) -> (B, E), not normalised."""
        return self.adapter(self.fuse(self.encode_image(pixels), self.encode_text(tokens)))

    def primitive_logits(self, A: torch.Tensor) -> dict[str, torch.Tensor]:
        """(B, E) -> {primitive: (B, n_bins)}: linear classifiers on the standardised embedding,
        for the reason given in predict_actions()."""
        a = self.heads_norm(A)
        return {n: head(a) for n, head in self.heads.items()}

    def predict_actions(self, A: torch.Tensor) -> torch.Tensor:           # (B, E) -> (B, K, 7)
        """The action head on the standardised embedding. Contrastive pretraining leaves A with a
        large component shared by all frames (its loss sees only normalised A), so the freshly
        initialised head saw nearly one input and L1 settled on the constant median: on the
        default LIBERO fine-tuning data the held-out L1 stayed at 0.90x the mean-action error
        from the LaDA checkpoint. ``action_norm`` (BatchNorm without affine, running statistics
        at eval) gives the head unit-variance per-frame differences: the default pipeline's
        LIBERO fine-tune (600 steps) ends at 0.63x (reports/metrics/finetune@lada-libero.json)."""
        return self.action_head(self.action_norm(A)).view(A.shape[0], self.cfg.chunk, 7)

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]


def count_parameters(model: nn.Module) -> dict[str, int]:
    total = sum(p.numel() for p in model.parameters())
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return {"total": total, "trainable": trainable}
