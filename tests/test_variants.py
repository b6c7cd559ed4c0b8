"""lada.variants: the one registry of the study's variants, and no dispatch on their names elsewhere.

(a) an AST scan of lada/, pipeline/, scripts/ and benchmarks/ for comparisons against a variant
name literal (``==``, ``!=``, ``is``, ``in``/``not in`` with a literal tuple/list/set), lookups with a
variant name as the key (``d["clip_rt"]``, ``d.get("clip_rt")``), dispatch tables keyed by
variant names, ``match`` cases on them and literal lists of variants, anywhere but lada/variants.py; (b) each registered
variant builds its objective and policy class from a tiny config, and the registry's facts are
what those objects do; (c) an unknown name is a one-line error naming the known ones.
"""

from __future__ import annotations

import ast
import math
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from train_fixtures import FinetuneItems, PretrainItems  # noqa: E402

from lada import variants as V  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCANNED = ("lada", "pipeline", "scripts", "benchmarks")
REGISTRY = ROOT / "lada" / "variants.py"
NAMES = frozenset(V.VARIANT_NAMES)
TINY = dict(batch_size=8, eval_every=100, eval_batches=1, checkpoint_every=100, optim={"warmup_steps": 1})

torch.set_num_threads(1)


# ---------------------------------------------------------------- (a) the scan

def _name(node: ast.AST) -> str | None:
    """The variant name a node is a literal of, else None."""
    return node.value if isinstance(node, ast.Constant) and node.value in NAMES else None


def _literal_names(node: ast.AST) -> list[str]:
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        return [n for n in map(_name, node.elts) if n]
    return []


def _dict_names(node: ast.AST) -> list[str]:
    return [n for n in map(_name, node.keys) if n] if isinstance(node, ast.Dict) else []


def dispatches(source: str, filename: str = "<string>") -> list[tuple[int, str]]:
    """(line, what) of each dispatch on a variant name literal in ``source``."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Compare):
            for left, op, right in zip([node.left, *node.comparators], node.ops, node.comparators):
                names = [n for n in (_name(left), _name(right)) if n]
                if isinstance(op, (ast.In, ast.NotIn)):
                    names += _literal_names(right)
                if names:
                    found.append((node.lineno, f"comparison {type(op).__name__} with {sorted(set(names))}"))
        elif isinstance(node, ast.Subscript):
            key = _name(node.slice)
            if key:
                found.append((node.lineno, f"lookup [{key!r}]"))
            elif _dict_names(node.value):
                found.append((node.lineno, f"dict literal keyed by {_dict_names(node.value)} indexed"))
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get":
            key = _name(node.args[0]) if node.args else None
            if key:
                found.append((node.lineno, f"lookup .get({key!r})"))
            elif _dict_names(node.func.value):
                found.append((node.lineno, f"dict literal keyed by {_dict_names(node.func.value)} .get()"))
        elif isinstance(node, ast.Dict):
            keys = _dict_names(node)
            # a table of behaviour (classes, functions, calls) keyed by variant names; a table of
            # numbers or strings (reported results) is data
            if len(keys) >= 2 and any(not isinstance(v, ast.Constant) for k, v in zip(node.keys, node.values)
                                      if k is not None and _name(k)):
                found.append((node.lineno, f"dispatch table keyed by {keys}"))
        elif isinstance(node, (ast.Tuple, ast.List, ast.Set)) and len(_literal_names(node)) >= 2:
            found.append((node.lineno, f"a list of variants {_literal_names(node)} (the registry's is VARIANT_NAMES)"))
        elif isinstance(node, ast.match_case):
            names = [n for p in ast.walk(node.pattern) if isinstance(p, ast.MatchValue) for n in [_name(p.value)] if n]
            if names:
                found.append((node.pattern.lineno, f"match case {names}"))
    return found


def test_the_scan_finds_each_kind_of_dispatch_and_leaves_data_alone():
    flagged = """
if cfg.variant == "clip_rt": pass
if "no_scl" != v: pass
if v in ("no_aw", "lada"): pass
if v not in ["x", "no_scl"]: pass
policy = {"lada": LadaPolicy, "clip_rt": ClipRtPolicy}[v]
policy = {"lada": LadaPolicy, "clip_rt": ClipRtPolicy}.get(v)
table = {"lada": make_a, "no_aw": make_b}
x = weights["no_aw"]
y = labels.get("clip_rt")
match v:
    case "clip_rt":
        pass
DEFAULT_VARIANTS = ["lada", "no_scl", "no_aw", "clip_rt"]
"""
    lines = sorted({line for line, _ in dispatches(flagged)})
    assert lines == [2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 14], dispatches(flagged)
    data = """
GENERALIZATION = {"cross_task_push": {"clip_rt": 0.0, "lada": 12.3}}
def f(variant="lada"): return {"lada": lada.__version__, "git_commit": None}
app = typer.Typer(name="lada")
if v == REFERENCE_VARIANT or get_variant(v).soft_labels: pass
"""
    assert dispatches(data) == []


def test_no_variant_name_dispatch_outside_the_registry():
    offending = []
    for top in SCANNED:
        for path in sorted((ROOT / top).rglob("*.py")):
            if path == REGISTRY or "__pycache__" in path.parts:
                continue
            rel = path.relative_to(ROOT)
            offending += [f"{rel}:{line}: {what}" for line, what in dispatches(path.read_text(), str(rel))]
    assert not offending, "dispatch on variant names outside lada/variants.py:\n" + "\n".join(offending)


def test_the_variant_list_is_defined_once():
    from lada import report
    from lada.train import config
    from pipeline import flows
    assert V.VARIANT_NAMES == ("lada", "no_scl", "no_aw", "clip_rt")
    assert config.VARIANTS == report.DEFAULT_VARIANTS == V.VARIANT_NAMES
    assert flows.DEFAULT_VARIANTS == list(V.VARIANT_NAMES)
    assert config.FINETUNE_OBJECTIVES == ("l1", "clip_rt")
    assert V.ABLATION_VARIANTS == report.ABLATION_VARIANTS == ("no_scl", "no_aw", "lada")
    assert report.REFERENCE_VARIANT == "lada"


# ---------------------------------------------------------------- (b) the registry's facts

def _pretrain_objective(name: str):
    from lada.model import LadaModel
    from lada.train import PretrainConfig
    torch.manual_seed(0)
    cfg = PretrainConfig(variant=name, **TINY)
    return cfg, V.get_variant(name).objective(LadaModel(cfg.model, cfg.spec()), cfg)


def _frozen(module: torch.nn.Module) -> set[str]:
    return {n for n, p in module.named_parameters() if not p.requires_grad and n.startswith("model.")}


@pytest.mark.parametrize("name", V.VARIANT_NAMES)
def test_each_variant_builds_its_objective_and_policy_class(name, monkeypatch):
    from lada.baselines.clip_rt import prompted
    from lada.policy import ClipRtPolicy, LadaPolicy
    from lada.soft_labels import hard_label_matrix, soft_label_matrix
    from lada.train.objectives import FinetuneObjective, LossWeighting, PretrainObjective
    from lada.train.pretraining import _collate
    v = V.get_variant(name)
    cfg, obj = _pretrain_objective(name)
    assert isinstance(obj, PretrainObjective) and obj.variant_spec is v and obj.family is v.family
    # the model's frozen parameters are those the family's freeze rules name
    frozen = [n[len("model."):] for n in _frozen(obj)]
    assert frozen and all(n.startswith(v.family.pretrain_frozen) for n in frozen)
    assert sorted(frozen) == sorted(n for n, _ in obj.model.named_parameters() if n.startswith(v.family.pretrain_frozen))
    # the policy class that evaluates and serves it
    assert v.family.policy_class() is (ClipRtPolicy if name == V.BASELINE_VARIANT else LadaPolicy)
    assert V.variant_for_policy(v.family.policy_class()).family is v.family

    # its text prompt: what the text tower encodes
    seen: list[list[str]] = []
    real = obj.model.tokenize
    monkeypatch.setattr(obj.model, "tokenize", lambda texts: (seen.append(list(texts)), real(texts))[1])
    ds = PretrainItems(8)
    vocab = None
    if v.family.motion_classes:
        from lada.train.clip_rt_vocab import fit_training_vocabulary
        from lada.train.objectives import set_vocabulary
        vocab = fit_training_vocabulary(ds, None, 0.0)
        set_vocabulary(obj, vocab)
    batch = _collate([ds[i] for i in range(8)], motion=vocab)
    with torch.no_grad():
        terms = obj(batch["image"], batch)
    bare = list(batch["instruction"])
    assert seen[0] == (prompted(bare) if v.family.motion_classes else bare)
    assert v.family.prompt(["open the drawer"]) == (prompted(["open the drawer"]) if v.family.motion_classes
                                                     else ["open the drawer"])

    # its loss: CLIP-RT*'s BCE over the batch extras, or LaDA's terms with the variant's targets
    if v.family.motion_classes:
        assert v.family.batch_extras == ("motion_class", "motion_keep") and set(terms) == {"L_CL"}
        assert batch["motion_class"].shape == (8, 7) and batch["motion_keep"].dtype == torch.bool
        assert LossWeighting(cfg)(0.3, 0.7) == (0.0, 1.0)
    else:
        assert v.family.batch_extras == () and "motion_class" not in batch
        assert set(terms) == {"L_a", "L_m", "L_CL", "L_IL", "H_S"}
        t, r, g = torch.tensor([0, 0, 1]), torch.tensor([2, 2, 2]), torch.tensor([1, 0, 1])
        expected = soft_label_matrix(t, r, g) if v.soft_labels else hard_label_matrix(t, r, g)
        assert torch.equal(obj.targets(t, r, g), expected)
        assert (obj.targets(t, r, g)[0, 1].item() == pytest.approx(2 / 3)) == v.soft_labels
        w = LossWeighting(cfg)(0.3, 0.7)
        assert (w == tuple(cfg.fixed_weights)) != v.adaptive_weights
        if v.adaptive_weights:
            assert math.isclose(w[0], 0.3 / (0.3 + 0.7), rel_tol=1e-6)

    # its fine-tuning objective, with the family's freeze rules
    for p in obj.model.parameters():
        p.requires_grad_(True)
    ft = FinetuneObjective(obj.model, v.family.finetune_objective)
    assert ft.family is v.family and V.get_family(v.family.finetune_objective) is v.family
    frozen = [n[len("model."):] for n in _frozen(ft)]
    assert frozen and all(n.startswith(v.family.finetune_frozen) for n in frozen)
    assert sorted(frozen) == sorted(n for n, _ in ft.model.named_parameters() if n.startswith(v.family.finetune_frozen))
    assert V.finetune_objective(name) == v.family.finetune_objective


def test_the_registry_says_what_each_ablation_removes():
    lada, no_scl, no_aw, clip_rt = (V.get_variant(n) for n in ("lada", "no_scl", "no_aw", "clip_rt"))
    assert (lada.soft_labels, lada.adaptive_weights, lada.ablates) == (True, True, None)
    assert (no_scl.soft_labels, no_scl.adaptive_weights) == (False, True)      # hard targets
    assert (no_aw.soft_labels, no_aw.adaptive_weights) == (True, False)        # fixed weights
    assert lada.family is no_scl.family is no_aw.family is V.LADA_FAMILY
    assert clip_rt.family is V.CLIP_RT_FAMILY and clip_rt.family.motion_classes
    assert clip_rt.family.finetune_term == "L_CL" and lada.family.finetune_term == "L1"
    # the labels are the paper's row names of its tables
    from lada import reported as R
    rows = {r.model for table in (R.LIBERO, R.MIMICGEN, R.ABLATION) for r in table}
    assert {v.label for v in V.VARIANTS.values()} <= rows
    assert [V.label(n) for n in V.ABLATION_VARIANTS] == [r.model for r in R.ABLATION]
    assert V.label("scratch") == "scratch"
    assert V.finetune_objective("scratch") == "l1"                  # no pretraining: LaDA's L1


def test_checkpoints_saved_with_a_variant_name_load_with_their_policy(tmp_path):
    """A pretraining checkpoint records its variant by name, a fine-tuning one its objective name:
    both still select their family (and config) after a save/load round trip."""
    from lada.policy import ClipRtPolicy, LadaPolicy, load_policy
    from lada.train import PretrainConfig
    from lada.train import checkpoint as C
    for name in V.VARIANT_NAMES:
        cfg, obj = _pretrain_objective(name)
        vocab = None
        if V.get_variant(name).family.motion_classes:      # CLIP-RT* checkpoints carry their vocabulary
            from lada.train.clip_rt_vocab import fit_training_vocabulary
            vocab = fit_training_vocabulary(PretrainItems(8), None, 0.0).to_dict()
        path = C.save(tmp_path / f"{name}.pt", {"kind": "pretrain", "config": cfg.to_dict(), "step": 0,
                                                "model": obj.model.state_dict(), "variant": name,
                                                "primitive_spec": cfg.spec().to_dict(), "action_stats": None,
                                                "clip_rt_vocabulary": vocab})
        ck = C.load(path)
        assert PretrainConfig.from_dict(ck["config"]) == cfg
        assert V.trained_name(ck) == name and V.checkpoint_family(ck) is V.get_variant(name).family
        if V.get_variant(name).family.motion_classes:       # CLIP-RT* evaluates straight from pretraining
            assert isinstance(load_policy(path), ClipRtPolicy)
        else:                                               # LaDA needs its fine-tuned action head
            with pytest.raises(ValueError, match="LadaPolicy needs an L1 fine-tuning checkpoint"):
                load_policy(path)
    for objective, cls in (("l1", LadaPolicy), ("clip_rt", ClipRtPolicy)):
        assert V.checkpoint_family({"kind": "finetune", "objective_name": objective}).policy_class() is cls
    assert V.checkpoint_family({"kind": "pretrain", "variant": "scratch"}) is None
    assert V.checkpoint_family({"kind": "finetune"}) is None


@pytest.mark.parametrize("objective", ["l1", "clip_rt"])
def test_a_finetuned_checkpoint_round_trips_to_its_policy(tmp_path, objective):
    from lada.policy import load_policy
    from lada.train import FinetuneConfig, finetune
    from lada.train import checkpoint as C
    cfg = FinetuneConfig(objective=objective, model={"chunk": 4}, steps=1, **TINY)
    finetune(cfg, tmp_path, train_data=FinetuneItems(8, chunk=4),
             heldout_data=FinetuneItems(8, chunk=4, seed=1))
    ck = C.load(tmp_path / "model.pt")
    assert ck["objective_name"] == objective and FinetuneConfig.from_dict(ck["config"]) == cfg
    family = V.get_family(objective)
    assert type(load_policy(tmp_path / "model.pt")) is family.policy_class()
    assert set(ck["objective"]) == ({"clip_rt.logit_scale", "clip_rt.logit_bias"} if family.motion_classes else set())


# ---------------------------------------------------------------- (c) unknown names

@pytest.mark.parametrize("bad", ["CLIP-RT", "scratch", "", None])
def test_an_unknown_variant_is_a_one_line_error_naming_the_known_ones(bad):
    with pytest.raises(ValueError) as e:
        V.get_variant(bad)
    msg = str(e.value)
    assert "\n" not in msg and repr(bad) in msg
    assert msg.endswith("known: lada, no_scl, no_aw, clip_rt")
    with pytest.raises(ValueError) as e:
        V.get_family("l2")
    assert "\n" not in str(e.value) and "known: l1, clip_rt" in str(e.value)


def test_run_names_are_a_variant_or_its_seed_replica():
    from lada.variants import VARIANT_NAMES, parse_run, run_name
    for v in VARIANT_NAMES:
        assert parse_run(v) == (v, None) and parse_run(run_name(v, 2)) == (v, 2) and run_name(v) == v
    assert parse_run("no_scl-s10") == ("no_scl", 10)
    for bad in ("lada-s", "lada-s01", "lada-sx", "lada-1", "nope-s1", "scratch", "-s1"):
        with pytest.raises(ValueError, match="unknown run"):
            parse_run(bad)
    with pytest.raises(ValueError):
        run_name("lada", -1)
    with pytest.raises(ValueError, match="unknown variant"):
        run_name("nope", 1)
