"""What a stage's MLflow run is tagged with beyond its stage, commit and params (``pipeline.tracking``):
its machine (``lada.host.*``) and its role, and the UI address that filters the runs by role."""

from __future__ import annotations

_PARAM_VALUE_MAX = 6000          # MLflow 3's limit on a tag value's length


def host_tags() -> dict[str, str]:
    """The run's machine as MLflow tags, so the UI can filter by it (``tags.`lada.host.cpu_model```);
    the metrics JSON holds the whole :func:`lada.hostinfo.host_info`, BLAS kernel included."""
    from lada.hostinfo import host_info
    h = host_info()
    return {"lada.host.cpu_model": str(h["cpu_model"])[:_PARAM_VALUE_MAX],
            "lada.host.simd": ",".join(h["cpu_simd_flags"]) or "-",
            "lada.host.torch_cpu": str(h["torch"].get("cpu_capability", "-")),
            "lada.host.mujoco": str(h["packages"].get("mujoco"))}


# the runs a reader opens first: the training stages (their curves, checkpoints and held-out metrics)
TRAINING_RUNS_FILTER = "tags.role = 'training'"
_DATA_STAGES = ("demos", "ingest", "label", "features")


def stage_role(stage: str) -> str:
    """The ``role`` tag of a stage's run, for filtering the runs table (MLflow's search has no IN
    on tags): training | evaluation | data | report."""
    if stage in ("pretrain", "finetune"):
        return "training"
    if stage in _DATA_STAGES:
        return "data"
    if stage.startswith("eval") or stage in ("experts_robustness", "mimicgen_multitask"):
        return "evaluation"
    return "report"


def ui_address(base: str = "http://127.0.0.1:5000", uri: str | None = None) -> str:
    """The MLflow UI address that opens the project's experiment on its training runs.

    MLflow 3's UI opens an experiment in "GenAI" mode (traces, "Send your first trace") unless the
    browser already chose otherwise: its mode is ``workflowType`` in the address, else the
    browser's stored choice, else GenAI, whatever the experiment's kind tag says. The address
    names ``workflowType=machine_learning`` and filters the runs table to the training stages."""
    from urllib.parse import urlencode
    from pipeline.tracking import _experiment_id, tracking_uri
    uri = uri or tracking_uri()
    exp = _experiment_id(uri)
    query = urlencode({"workflowType": "machine_learning", "searchFilter": TRAINING_RUNS_FILTER})
    return f"{base.rstrip('/')}/#/experiments/{exp}/runs?{query}"
