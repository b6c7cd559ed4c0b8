"""Orchestration only: the `lada` CLI, MLflow tracking, Prefect flows. No tensors, no losses."""
