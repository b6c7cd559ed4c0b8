"""The registry of the study's variants: the one place that names them and says how they differ.

Four variants (``PretrainConfig.variant``, the ``<variant>`` of every run folder and DVC stage):

* ``lada``    the full method: soft contrastive labels S, adaptive loss weights (paper §3.3)
* ``no_scl``  "w/o SCL": hard targets (1 only where all three primitives match)
* ``no_aw``   "w/o AW": fixed loss weights (``PretrainConfig.fixed_weights``)
* ``clip_rt`` "CLIP-RT*": the baseline, with its own objective (multi-positive sigmoid BCE of the
  context against a vocabulary of language motions fitted to the training actions, one group per
  axis and one for the gripper: ``lada.baselines.clip_rt``), its published prompt and its own policy class

The three LaDA variants share one :class:`Family` (embedding, fine-tuning objective, policy class,
freeze rules); CLIP-RT* is a family of its own. Code elsewhere asks a :class:`Variant` or
:class:`Family` for a fact (``get_variant(name).soft_labels``, ``family.policy_class()``) instead of
comparing names; ``tests/test_variants.py`` scans the code base for comparisons against a variant
name outside this module. Display labels (``Variant.label``) are the paper's row names.

Nothing heavy is imported here (``lada.train.config`` reads :data:`VARIANT_NAMES`): torch and the
CLIP-RT* module are imported when a method needs them; the objective and policy classes, whose
modules import this one, are named by ``"module:Class"`` and resolved on use.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Callable, Mapping


def _bare(instructions: list[str]) -> list[str]:
    """LaDA encodes the instruction as given (the paper's L_t)."""
    return list(instructions)


def _clip_rt_prompt(instructions: list[str]) -> list[str]:
    from lada.baselines.clip_rt import prompted
    return prompted(instructions)


def _action_embedding(model: Any, images: Any, texts: list[str], **obs: Any) -> Any:
    """LaDA's action embedding A: the instruction-conditioned (FiLM) image features through the
    adapter; ``obs``: the other observation inputs (``LadaModel.embed_obs`` keywords)."""
    return model.embed_obs(images, texts, **obs) if obs else model.embed(images, texts)


def _clip_rt_context(model: Any, images: Any, texts: list[str], wrist: Any = None, state: Any = None,
                     inputs: tuple[str, ...] | None = None) -> Any:
    """CLIP-RT*'s context ``normalize(v) + normalize(l)``: no FiLM, adapter or primitive heads.
    ``v`` is the agentview feature plus those of the model's other observation inputs (``inputs``,
    default the model's ``cfg.inputs``), summed as LaDA sums them before FiLM (lada.obs_inputs):
    both methods read the same observations, so their comparison is of the method alone."""
    from lada.baselines.clip_rt import context
    from lada.obs_inputs import add_inputs
    v = model.image_features(images)                                      # (B, E)
    use = tuple(model.cfg.inputs) if inputs is None else tuple(inputs)
    if use != ("image",):
        v = add_inputs(model, v, wrist, state, use)
    return context(v, model.embed_texts(texts, trim=True))


def _import(path: str) -> Any:
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


_LOGIT = ("clip.logit_scale", "clip.logit_bias")      # CLIP's own contrastive scale: never trained
# the heads of the optional observation inputs (lada.model.OBS_HEAD_PREFIXES): pretraining learns the
# action representation from (V_t, L_t) only, so they stay frozen there; fine-tuning trains them
_OBS_HEADS = ("wrist_head.", "state_proj.")
# the classes the registry names live in modules that import it: referred to by "module:Class"
PRETRAIN_OBJECTIVE = "lada.train.objectives:PretrainObjective"


@dataclass(frozen=True)
class Family:
    """What a variant's model is trained and queried with, in pretraining, fine-tuning, evaluation
    and serving: LaDA's (the full method and its two ablations) or CLIP-RT*'s."""

    name: str
    finetune_objective: str             # FinetuneConfig.objective; a fine-tuning checkpoint's "objective_name"
    motion_classes: bool                # trains / predicts CLIP-RT*'s per-group motion phrases (sigmoid BCE): no L_IL, no L1 head
    prompt: Callable[[list[str]], list[str]]                # instructions -> the texts the text tower encodes
    embedding: Callable[[Any, Any, list[str]], Any]         # (model, uint8 images or cached features, texts) -> (n, E)
    policy: str                         # "module:Class" of the evaluation / serving policy
    pretrain_frozen: tuple[str, ...]    # parameter-name prefixes of the model that pretraining freezes
    finetune_frozen: tuple[str, ...]    # ... and that fine-tuning freezes
    # reads the model's optional observation inputs (ModelConfig.inputs: wrist_image, state) in
    # fine-tuning, evaluation and serving; False: the agentview frame and the instruction only
    # (CLIP-RT as published; both families here read them, so that they see the same observations)
    reads_inputs: bool = False

    @property
    def batch_extras(self) -> tuple[str, ...]:
        """Batch keys the collate function must add beyond the dataset's items (from the items'
        actions and ``prev_gripper``): CLIP-RT*'s (n, 7) phrase ids of each sample's action, one per
        group, and whether the sample is trained on (not an OFT no-op frame)."""
        return ("motion_class", "motion_keep") if self.motion_classes else ()

    @property
    def finetune_term(self) -> str:
        """The loss term fine-tuning minimises."""
        return "L_CL" if self.motion_classes else "L1"

    def embed(self, model: Any, images: Any, instructions: list[str], **obs: Any) -> Any:
        """(n, H, W, 3) uint8 images, n instructions -> (n, E): A for LaDA, the context for CLIP-RT*.
        ``obs``: ``LadaModel.embed_obs`` keywords (``wrist``, ``state``, ``inputs``), passed on
        where the family reads the optional inputs and dropped where it does not."""
        if obs and self.reads_inputs:
            return self.embedding(model, images, self.prompt(instructions), **obs)
        return self.embedding(model, images, self.prompt(instructions))

    def inputs(self, model_inputs: tuple[str, ...]) -> tuple[str, ...]:
        """The observation inputs this family's models read, of a model's ``cfg.inputs``."""
        return tuple(model_inputs) if self.reads_inputs else ("image",)

    def policy_class(self) -> type:
        return _import(self.policy)


LADA_FAMILY = Family(
    name="lada", finetune_objective="l1", motion_classes=False, prompt=_bare, embedding=_action_embedding,
    policy="lada.policy:LadaPolicy",
    pretrain_frozen=("action_head.", *_OBS_HEADS, *_LOGIT),   # pretraining never trains the action head
    finetune_frozen=("heads.", *_LOGIT),             # fine-tuning never trains the primitive heads
    reads_inputs=True)
CLIP_RT_FAMILY = Family(
    name="clip_rt", finetune_objective="clip_rt", motion_classes=True, prompt=_clip_rt_prompt,
    embedding=_clip_rt_context, policy="lada.policy:ClipRtPolicy",
    pretrain_frozen=("action_head.", "heads.", "film.", "adapter.", *_OBS_HEADS, *_LOGIT),
    # the inputs' heads train here, as LaDA's do: CLIP-RT* reads what LaDA reads (issue 39)
    finetune_frozen=("action_head.", "heads.", "film.", "adapter.", *_LOGIT),
    reads_inputs=True)

# FinetuneConfig.objective -> its family, in the order configs list them
FINETUNE_OBJECTIVES: dict[str, Family] = {f.finetune_objective: f for f in (LADA_FAMILY, CLIP_RT_FAMILY)}


@dataclass(frozen=True)
class Variant:
    """One variant of the study: its family and, for LaDA's, which of the method's parts it keeps."""

    name: str
    label: str                          # the paper's row name ("LaDA", "w/o SCL", ...)
    family: Family
    soft_labels: bool                   # contrastive targets: soft S (True) or hard (False; CLIP-RT*: its own)
    adaptive_weights: bool              # (w_IL, w_CL) from AdaptiveWeights, else fixed (CLIP-RT*: L_CL only)
    ablates: str | None = None          # the part of LaDA this ablation removes (Table 3's rows)

    def targets(self, t: Any, r: Any, g: Any, soft_weights: tuple[float, float, float]) -> Any:
        """(N,) primitive ids ×3 -> (N, N) contrastive targets: soft S, or hard."""
        from lada.soft_labels import hard_label_matrix, soft_label_matrix
        return soft_label_matrix(t, r, g, weights=soft_weights) if self.soft_labels else hard_label_matrix(t, r, g)

    def objective(self, model: Any, cfg: Any) -> Any:
        """The pretraining objective (an ``nn.Module`` wrapping ``model``) for a config of this
        variant; it reads the variant's facts back from this registry."""
        if cfg.variant != self.name:
            raise ValueError(f"config is for variant {cfg.variant!r}, not {self.name!r}")
        return _import(PRETRAIN_OBJECTIVE)(model, cfg)


VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("lada", "LaDA", LADA_FAMILY, soft_labels=True, adaptive_weights=True),
    Variant("no_scl", "w/o SCL", LADA_FAMILY, soft_labels=False, adaptive_weights=True,
            ablates="soft contrastive labels"),
    Variant("no_aw", "w/o AW", LADA_FAMILY, soft_labels=True, adaptive_weights=False,
            ablates="adaptive weights"),
    Variant("clip_rt", "CLIP-RT*", CLIP_RT_FAMILY, soft_labels=False, adaptive_weights=False),
)}
VARIANT_NAMES: tuple[str, ...] = tuple(VARIANTS)        # the one list of the study's variants

REFERENCE_VARIANT = "lada"          # the full method: the reference of the paired differences
BASELINE_VARIANT = "clip_rt"        # the baseline the generalization studies compare it with
# Table 3's rows in the paper's order: each ablation, then the full method
ABLATION_VARIANTS: tuple[str, ...] = (*(n for n, v in VARIANTS.items() if v.ablates), REFERENCE_VARIANT)


def get_variant(name: str) -> Variant:
    """The registered variant ``name``; ``ValueError`` naming the known ones otherwise."""
    try:
        return VARIANTS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown variant {name!r}; known: {', '.join(VARIANT_NAMES)}") from None


# A seed replica of a variant's learning chain is the run ``<variant>-s<seed>`` (``lada-s1``: LaDA
# trained with seed 1): its run folders, DVC stages and MLflow runs carry the run name; a bare
# variant name is the run under params' top-level ``seed``. The '-s' cannot clash with a variant:
# variant names are identifiers of lowercase letters and underscores.
SEED_SEPARATOR = "-s"


def run_name(variant: str, seed: int | None = None) -> str:
    """The run of ``variant`` under ``seed`` (None: the top-level seed's, the bare name)."""
    get_variant(variant)
    if seed is None:
        return variant
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"a run's seed must be an int >= 0, got {seed!r}")
    return f"{variant}{SEED_SEPARATOR}{seed}"


def parse_run(name: str) -> tuple[str, int | None]:
    """``"lada-s1" -> ("lada", 1)``, ``"lada" -> ("lada", None)``; ``ValueError`` naming the known
    variants for anything else (``scratch``, a fine-tune without pretraining, is the caller's)."""
    base, sep, tail = str(name).rpartition(SEED_SEPARATOR)
    if sep and base in VARIANTS and tail.isdigit() and str(int(tail)) == tail:
        return base, int(tail)
    if name in VARIANTS:
        return str(name), None
    raise ValueError(f"unknown run {name!r}: a variant ({', '.join(VARIANT_NAMES)}) or "
                     f"<variant>{SEED_SEPARATOR}<seed> (e.g. {VARIANT_NAMES[0]}{SEED_SEPARATOR}1)")


def get_family(objective: str) -> Family:
    """The family of a fine-tuning objective name (``FinetuneConfig.objective``)."""
    try:
        return FINETUNE_OBJECTIVES[objective]
    except (KeyError, TypeError):
        raise ValueError(f"unknown fine-tuning objective {objective!r}; known: "
                         f"{', '.join(FINETUNE_OBJECTIVES)}") from None


def label(name: str) -> str:
    """A variant's display label; any other name (a row of unknown origin) as it is."""
    v = VARIANTS.get(name)
    return v.label if v is not None else name


def finetune_objective(name: str) -> str:
    """The ``FinetuneConfig.objective`` a fine-tune after pretraining variant ``name`` uses; a name
    that is no variant (``scratch``: no pretraining) fine-tunes with LaDA's L1."""
    v = VARIANTS.get(name)
    return (v.family if v is not None else LADA_FAMILY).finetune_objective


def trained_name(ck: Mapping[str, Any]) -> Any:
    """What a checkpoint says it was trained as: a fine-tuning checkpoint's ``objective_name``, a
    pretraining checkpoint's ``variant`` (None where it says nothing)."""
    return ck.get("objective_name") if ck["kind"] == "finetune" else ck.get("variant")


def checkpoint_family(ck: Mapping[str, Any]) -> Family | None:
    """The family a checkpoint was trained with (see :func:`trained_name`); None if unknown."""
    name = trained_name(ck)
    if ck["kind"] == "finetune":
        return FINETUNE_OBJECTIVES.get(name) if isinstance(name, str) else None
    v = VARIANTS.get(name) if isinstance(name, str) else None
    return v.family if v is not None else None


def variant_for_policy(policy_cls: type) -> Variant:
    """The first registered variant served by ``policy_cls`` (LadaPolicy: lada; ClipRtPolicy: clip_rt)."""
    for v in VARIANTS.values():
        if issubclass(policy_cls, v.family.policy_class()):
            return v
    raise ValueError(f"no variant is served by {policy_cls.__name__}")
