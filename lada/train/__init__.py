"""Training: contrastive pretraining (the LaDA objective, its ablations, CLIP-RT*) and
fine-tuning, resumable (``resume=True``) and DDP-ready (run under ``torchrun``).

Public entry points: ``pretrain`` (lada.train.pretraining), ``finetune`` (lada.train.finetuning)
and their configs (lada.train.config)."""

from lada.train.config import AugmentConfig, FinetuneConfig, OptimConfig, PretrainConfig
from lada.train.finetuning import finetune
from lada.train.pretraining import pretrain

__all__ = ["AugmentConfig", "FinetuneConfig", "OptimConfig", "PretrainConfig", "finetune", "pretrain"]
