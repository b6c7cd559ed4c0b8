"""Typed configurations of pretraining and fine-tuning.

A config is a tree of frozen dataclasses that validates itself in ``__post_init__``, converts to a
plain dict of primitive types (``to_dict``: what a checkpoint stores, so ``torch.load(...,
weights_only=True)`` can read it back) and is rebuilt from such a dict or a params.yaml section
(``from_dict``: unknown keys are an error naming them). ``diff_keys`` lists the dotted keys in
which two config dicts differ: what a refused resume reports.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from lada import variants as _variants

VARIANTS = _variants.VARIANT_NAMES                               # the registry's (lada.variants)
FINETUNE_OBJECTIVES = tuple(_variants.FINETUNE_OBJECTIVES)       # ("l1", "clip_rt")
NORMALIZATIONS = ("q01_q99", "mean_std")


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


# field annotation -> (check, what is expected); annotations are strings (``from __future__ import annotations``)
_TYPE_CHECKS: dict[str, tuple[Any, str]] = {
    "int": (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    "float": (lambda v: _is_num(v) and math.isfinite(v), "a finite number"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "str": (lambda v: isinstance(v, str), "a string"),
    "str | None": (lambda v: v is None or isinstance(v, str), "a string or null"),
    "tuple[float, float]": (lambda v: isinstance(v, (tuple, list)) and len(v) == 2
                            and all(_is_num(x) and math.isfinite(x) for x in v), "a list of 2 finite numbers"),
    "tuple[float, float, float]": (lambda v: isinstance(v, (tuple, list)) and len(v) == 3
                                   and all(_is_num(x) and math.isfinite(x) for x in v), "a list of 3 finite numbers"),
}


def check_types(obj: Any, prefix: str = "") -> None:
    """Each field of a config dataclass holds a value of its annotated type (ints are integers,
    floats finite numbers, ...): the first that does not raises ``ValueError("<key>: expected ...,
    found ...")`` before any comparison of the value could fail less clearly."""
    for f in dataclasses.fields(obj):
        check = _TYPE_CHECKS.get(f.type if isinstance(f.type, str) else getattr(f.type, "__name__", ""))
        if check is not None and not check[0](getattr(obj, f.name)):
            raise ValueError(f"{prefix}{f.name}: expected {check[1]}, found {getattr(obj, f.name)!r}")


def _model_config(d: Any) -> Any:
    from lada.model import ModelConfig   # lazy: lada.model imports open_clip
    if isinstance(d, ModelConfig):
        return d
    return _build(ModelConfig, dict(d or {}), "model")


def _build(cls: type, d: Mapping[str, Any], where: str) -> Any:
    """``cls(**d)`` with nested dataclasses built from dicts, and unknown keys reported."""
    known = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = set(d) - set(known)
    if unknown:
        raise ValueError(f"unknown {where} keys {sorted(unknown)}; known: {sorted(known)}")
    kwargs = {}
    for k, v in d.items():
        sub = _NESTED.get((cls.__name__, k))
        if sub is not None and isinstance(v, Mapping):
            v = _build(sub, v, f"{where}.{k}")
        elif isinstance(v, list):
            v = tuple(v)
        kwargs[k] = v
    return cls(**kwargs)


def to_plain(x: Any) -> Any:
    """Dataclasses/tuples/dicts -> dicts, lists and scalars only (safe for weights_only loading)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        if hasattr(x, "to_dict"):
            return to_plain(x.to_dict())
        return {f.name: to_plain(getattr(x, f.name)) for f in dataclasses.fields(x)
                if f.init and not f.name.startswith("_")}
    if isinstance(x, Mapping):
        return {str(k): to_plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_plain(v) for v in x]
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    raise TypeError(f"config value {x!r} of type {type(x).__name__} is not a plain type")


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, Mapping):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out or {prefix[:-1]: {}}
    return {prefix[:-1]: d}


def diff_keys(a: Mapping[str, Any], b: Mapping[str, Any], ignore: tuple[str, ...] = ()) -> list[str]:
    """Dotted keys whose values differ between two (nested) config dicts, sorted."""
    fa, fb = _flatten(to_plain(a)), _flatten(to_plain(b))
    keys = sorted(set(fa) | set(fb))
    return [k for k in keys if fa.get(k, "<missing>") != fb.get(k, "<missing>")
            and not any(k == i or k.startswith(i + ".") for i in ignore)]


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with linear warm-up then cosine decay to ``min_lr_ratio · lr``."""

    lr: float = 3e-4
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.98)
    eps: float = 1e-6
    warmup_steps: int = 20
    min_lr_ratio: float = 0.0
    grad_clip: float = 1.0          # max global grad norm; <= 0 disables clipping

    def __post_init__(self) -> None:
        check_types(self, "optim.")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"optim.lr must be a positive number, got {self.lr}")
        if self.weight_decay < 0 or self.eps <= 0 or self.warmup_steps < 0:
            raise ValueError(f"optim: need weight_decay >= 0, eps > 0, warmup_steps >= 0: {self}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"optim.betas must be two numbers in [0, 1), got {self.betas}")
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"optim.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")


@dataclass(frozen=True)
class AugmentConfig:
    """OpenVLA's RLDS image augmentation (random resized crop at area ``crop_scale``, aspect 1,
    then brightness / contrast / saturation / hue jitter, in that order)."""

    enabled: bool = True
    crop_scale: float = 0.9
    brightness: float = 0.2                       # additive delta in [-b, b] on [0, 1] pixels
    contrast: tuple[float, float] = (0.8, 1.2)
    saturation: tuple[float, float] = (0.8, 1.2)
    hue: float = 0.05                             # shift in [-h, h] of the hue circle (0..1)

    def __post_init__(self) -> None:
        check_types(self, "augment.")
        if not 0 < self.crop_scale <= 1:
            raise ValueError(f"augment.crop_scale must be in (0, 1], got {self.crop_scale}")
        if not 0 <= self.brightness <= 1 or not 0 <= self.hue <= 0.5:
            raise ValueError(f"augment: need brightness in [0, 1] and hue in [0, 0.5]: {self}")
        for name in ("contrast", "saturation"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"augment.{name} must be (lo, hi) with 0 <= lo <= hi, got {(lo, hi)}")


@dataclass(frozen=True)
class RunConfig:
    """What every training run shares: data, schedule, checkpoints, devices."""

    sources: Mapping[str, str] = field(default_factory=dict)   # dataset name -> frames dir
    heldout_fraction: float = 0.1
    batch_size: int = 32            # global batch (split evenly over ranks)
    steps: int = 200
    optim: OptimConfig = field(default_factory=OptimConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    eval_every: int = 100           # held-out evaluation every N steps (and always at the end)
    eval_batches: int = 8
    checkpoint_every: int = 50      # last.pt every N steps (and always at the end)
    keep_periodic: bool = False     # also keep checkpoints/step_XXXXXXX.pt
    seed: int = 0
    deterministic: bool = False     # torch.use_deterministic_algorithms (CPU resume exactness)
    bf16: bool = True               # bf16 autocast, on CUDA only
    num_workers: int = 0
    decode_cache_mb: float = 1024.0  # decoded training images kept in memory (lada.data.frames); 0 = off
    # image features of a frozen trunk cached by `lada features`: <feature_root>/<source name> for
    # every source (lada.data.features); null trains end to end from the frames
    feature_root: str | None = None
    # CPU threads of torch's intra-op pool and of BLAS/OpenMP (lada.train.loop.configure_threads, set
    # when the run starts); 0 leaves the process's default (torch: one per core). On the 2-core
    # machine, under load, a fine-tune step took 1.0 s with 2 threads and 0.21 s with 1
    threads: int = 1

    def _validate_run(self) -> None:
        for name, sub in (("optim", OptimConfig), ("augment", AugmentConfig)):
            v = getattr(self, name)
            if isinstance(v, Mapping):
                object.__setattr__(self, name, _build(sub, v, name))
            elif not isinstance(v, sub):
                raise ValueError(f"{name} must be a {sub.__name__} or a dict, got {type(v).__name__}")
        check_types(self)
        if not isinstance(self.sources, Mapping):
            raise ValueError(f"sources: expected a mapping of name -> frames directory, found {self.sources!r}")
        object.__setattr__(self, "sources", dict(self.sources))
        if not 0 <= self.heldout_fraction < 1:
            raise ValueError(f"heldout_fraction must be in [0, 1), got {self.heldout_fraction}")
        for k in ("batch_size", "steps", "eval_every", "eval_batches", "checkpoint_every"):
            if getattr(self, k) <= 0:
                raise ValueError(f"{k}: expected a positive integer, found {getattr(self, k)!r}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")
        if isinstance(self.threads, bool) or not isinstance(self.threads, int) or self.threads < 0:
            raise ValueError(f"threads must be an integer >= 0 (0: the process default), got {self.threads!r}")
        if self.decode_cache_mb < 0:
            raise ValueError(f"decode_cache_mb must be >= 0, got {self.decode_cache_mb}")
        for name, path in dict(self.sources).items():
            if not isinstance(path, str) or not path:
                raise ValueError(f"sources.{name} must be a directory path, got {path!r}")
        if self.feature_root is not None and self.augment.enabled:
            raise ValueError("feature_root: cached trunk features cannot be augmented (augment changes "
                             "pixels); set augment.enabled false or feature_root null")

    def to_dict(self) -> dict[str, Any]:
        return {f.name: to_plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Any:
        return _build(cls, dict(d), cls.__name__)


@dataclass(frozen=True)
class PretrainConfig(RunConfig):
    """Contrastive pretraining (paper §3.3): ``L_total = w_CL·(L_a + λ·L_m) + w_IL·L_IL``."""

    variant: str = "lada"
    model: Any = None                                    # lada.model.ModelConfig (dict accepted)
    primitives: Mapping[str, Any] = field(default_factory=dict)   # PrimitiveSpec params
    source_weights: Mapping[str, float] = field(default_factory=dict)   # sampling weight per source
    shuffle_buffer: int = 1000
    temperature: float = 0.07
    lam: float = 1.0                                     # λ of L_CL = L_a + λ·L_m
    soft_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)   # (w_t, w_r, w_g) of S
    aw_window: int = 50                                  # moving-average window of AdaptiveWeights
    fixed_weights: tuple[float, float] = (0.5, 0.5)      # (w_IL, w_CL) of the no_aw ablation

    def __post_init__(self) -> None:
        object.__setattr__(self, "model", _model_config(self.model))
        self._validate_run()
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if not (self.temperature > 0 and self.lam >= 0 and self.aw_window > 0 and self.shuffle_buffer > 0):
            raise ValueError(f"need temperature > 0, lam >= 0, aw_window > 0, shuffle_buffer > 0: "
                             f"{self.temperature}, {self.lam}, {self.aw_window}, {self.shuffle_buffer}")
        if len(self.soft_weights) != 3 or min(self.soft_weights) < 0 or sum(self.soft_weights) <= 0:
            raise ValueError(f"soft_weights must be 3 numbers >= 0 with a positive sum, got {self.soft_weights}")
        if len(self.fixed_weights) != 2 or min(self.fixed_weights) < 0:
            raise ValueError(f"fixed_weights must be (w_IL, w_CL) >= 0, got {self.fixed_weights}")
        unknown = set(self.source_weights) - set(self.sources)
        if unknown:
            raise ValueError(f"source_weights names {sorted(unknown)} that are not in sources {sorted(self.sources)}")
        self.spec()   # validates the primitives section

    def spec(self) -> Any:
        from lada.primitives import PrimitiveSpec
        return PrimitiveSpec.from_params(dict(self.primitives))


@dataclass(frozen=True)
class FinetuneConfig(RunConfig):
    """Fine-tuning (paper §3.4): L1 on chunks of K = ``model.chunk`` actions (or the CLIP-RT*
    objective for the baseline), from a pretrained checkpoint or from scratch (``pretrained=None``)."""

    objective: str = "l1"
    pretrained: str | None = None                         # path of a pretraining checkpoint
    model: Any = None
    primitives: Mapping[str, Any] = field(default_factory=dict)   # used when there is no checkpoint
    normalization: str = "q01_q99"                        # action targets -> [-1, 1] per dimension
    task_ratio: Any = 1.0            # fraction of each task's demonstrations used (float, or instruction -> fraction)
    source_ratio: Mapping[str, float] = field(default_factory=dict)   # source name -> the fraction kept of
    # each of its instructions that task_ratio does not name (the generalization study's data ratio:
    # source names, unlike instructions, can be set from `dvc exp run -S`)
    instructions: tuple[str, ...] | None = None           # restrict training to these tasks
    exclude_instructions: tuple[str, ...] = ()           # never trained on: task_ratio 0 for each (a list
    # value, so a profile can set it where instruction keys cannot be written)

    def __post_init__(self) -> None:
        object.__setattr__(self, "model", _model_config(self.model))
        self._validate_run()
        if self.objective not in FINETUNE_OBJECTIVES:
            raise ValueError(f"objective must be one of {FINETUNE_OBJECTIVES}, got {self.objective!r}")
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {self.normalization!r}")
        ratios = dict(self.task_ratio).values() if isinstance(self.task_ratio, Mapping) else [self.task_ratio]
        # 0 is allowed per instruction: the generalization study's "0 % of the held-out task"
        if not all(isinstance(r, (int, float)) and 0 <= r <= 1 for r in ratios):
            raise ValueError(f"task_ratio must be in [0, 1] (or a dict of such per instruction), got {self.task_ratio}")
        if isinstance(self.task_ratio, Mapping):
            object.__setattr__(self, "task_ratio", dict(self.task_ratio))
        object.__setattr__(self, "source_ratio", dict(self.source_ratio or {}))
        object.__setattr__(self, "exclude_instructions", tuple(str(i) for i in self.exclude_instructions or ()))
        bad = {k: v for k, v in self.source_ratio.items()
               if not isinstance(v, (int, float)) or not 0 <= v <= 1 or k not in (self.sources or {})}
        if bad:
            raise ValueError(f"source_ratio must map names of sources {sorted(self.sources or {})} to [0, 1], got {bad}")
        if self.pretrained is not None and not isinstance(self.pretrained, str):
            raise ValueError(f"pretrained must be a checkpoint path or null, got {self.pretrained!r}")
        self.spec()

    def spec(self) -> Any:
        from lada.primitives import PrimitiveSpec
        return PrimitiveSpec.from_params(dict(self.primitives))

    def instruction_ratios(self, instructions_of: Callable[[Mapping[str, str]], list[str]]) -> dict[str, float] | None:
        """instruction -> the fraction of its demonstrations trained on (None: all of every one).
        Later rules win: a uniform ``task_ratio`` (each instruction of ``sources``), then
        ``source_ratio`` (each instruction of that source), then ``task_ratio``'s named
        instructions, then ``exclude_instructions`` (0). ``instructions_of(sources)`` lists the
        instructions in the given sources' frames (lada.train.finetuning reads their Parquet)."""
        named = self.task_ratio if isinstance(self.task_ratio, dict) else None
        ratio: dict[str, float] | None = None
        if named is None and self.task_ratio != 1:
            ratio = {i: float(self.task_ratio) for i in instructions_of(self.sources)}
        if self.source_ratio:
            ratio = {**(ratio or {}), **{i: float(r) for name, r in sorted(self.source_ratio.items())
                                         for i in instructions_of({name: self.sources[name]})}}
        if named is not None:
            ratio = {**(ratio or {}), **named}
        if self.exclude_instructions:
            ratio = {**(ratio or {}), **{i: 0.0 for i in self.exclude_instructions}}
        return ratio


_NESTED: dict[tuple[str, str], type] = {}
for _cls in (RunConfig, PretrainConfig, FinetuneConfig):
    _NESTED[(_cls.__name__, "optim")] = OptimConfig
    _NESTED[(_cls.__name__, "augment")] = AugmentConfig
