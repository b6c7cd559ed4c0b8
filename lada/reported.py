"""The paper's published numbers, transcribed from ``../shared/paper/lada.tex`` (success rates in %).

These are *reported* values: the report puts them beside our measured rows and never mixes the two.
Row order and values follow the paper's tables exactly; ``tests/test_report.py`` re-parses the
LaTeX source (when present) and checks every number against this file.
"""

from __future__ import annotations

from typing import NamedTuple

LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
LIBERO_COLUMNS = ("Spatial", "Object", "Goal", "Long")          # libero_10 is LIBERO-Long
MIMICGEN_TASKS = ("Coffee_D0", "Coffee_D1", "Stack_D0", "Stack_D1", "StackThree_D0", "StackThree_D1",
                  "Threading_D0", "ThreePieceAssembly_D0", "ThreePieceAssembly_D1")
MIMICGEN_COLUMNS = ("C_D0", "C_D1", "S_D0", "S_D1", "ST_D0", "ST_D1", "T_D0", "TPA_D0", "TPA_D1")


class ReportedRow(NamedTuple):
    model: str
    params: str | None            # parameter count as printed ("0.6B", "/" = not given -> None)
    values: tuple[float, ...]     # one per column, in the table's column order
    avg: float


# Table 1 (tab:libero_results): Spatial, Object, Goal, Long, Avg.
LIBERO: tuple[ReportedRow, ...] = (
    ReportedRow("UniACT", "0.5B", (65.0, 78.0, 68.0, 47.0), 64.5),
    ReportedRow("LAPA", "7B", (73.8, 74.6, 58.8, 55.4), 65.7),
    ReportedRow("DP", "147M", (78.3, 92.5, 68.3, 50.5), 72.4),
    ReportedRow("Octo", "93M", (78.9, 85.7, 84.6, 51.1), 75.1),
    ReportedRow("OpenVLA", "7.5B", (84.7, 88.4, 79.2, 53.7), 76.5),
    ReportedRow("MDT", "380M", (78.5, 87.5, 73.5, 64.8), 76.1),
    ReportedRow("CLIP-RT*", "0.6B", (86.8, 77.2, 86.8, 59.4), 77.5),
    ReportedRow("SpatialVLA", "4B", (88.2, 89.9, 78.6, 55.5), 78.1),
    ReportedRow("CoT-VLA", "7B", (87.5, 91.6, 87.6, 69.0), 81.1),
    ReportedRow("WorldVLA", None, (87.6, 96.2, 83.4, 60.0), 81.8),
    ReportedRow("Dita", "334M", (84.2, 96.3, 85.4, 63.8), 82.4),
    ReportedRow("ThinkAct", "7B", (88.3, 91.4, 87.1, 70.9), 84.4),
    ReportedRow("π-FAST", "2B", (96.4, 96.8, 88.6, 60.2), 85.5),
    ReportedRow("GR00T-N1.5", "3B", (92.0, 92.0, 86.0, 76.0), 86.5),
    ReportedRow("MolmoAct", "7B", (87.0, 95.4, 87.6, 77.2), 86.6),
    ReportedRow("FlowVLA", "8.5B", (93.2, 95.0, 91.6, 72.6), 88.1),
    ReportedRow("CLIP-RT", "1.3B", (95.2, 99.2, 94.2, 83.8), 93.1),
    ReportedRow("LaDA", "0.6B", (95.2, 99.2, 93.6, 86.4), 93.6),
)

# Table 2 (tab:mimicgen_results): the nine MimicGen tasks of MIMICGEN_TASKS, Avg.
MIMICGEN: tuple[ReportedRow, ...] = (
    ReportedRow("OpenVLA", None, (42, 18, 84, 86, 36, 20, 20, 28, 8), 38),
    ReportedRow("Task-conditioned", None, (66, 24, 88, 68, 30, 6, 74, 20, 0), 42),
    ReportedRow("Subgoal-conditioned", None, (76, 26, 88, 74, 24, 6, 78, 20, 2), 44),
    ReportedRow("Motion-conditioned", None, (68, 32, 92, 84, 38, 16, 58, 30, 4), 47),
    ReportedRow("Subgoal self-reflection", None, (80, 32, 88, 78, 32, 6, 80, 34, 2), 48),
    ReportedRow("Phoenix", None, (94, 48, 96, 86, 50, 20, 68, 52, 6), 58),
    ReportedRow("CLIP-RT*", None, (77, 34, 93, 87, 68, 52, 32, 11, 4), 51),
    ReportedRow("LaDA", None, (94, 46, 96, 95, 76, 71, 48, 50, 25), 67),
)

# Table 3 (tab:ablation_libero): Spatial, Object, Goal, Long, Average.
ABLATION: tuple[ReportedRow, ...] = (
    ReportedRow("w/o SCL", None, (79.2, 82.8, 76.6, 63.4), 75.5),
    ReportedRow("w/o AW", None, (93.6, 94.4, 87.2, 74.4), 87.4),
    ReportedRow("LaDA", None, (95.2, 99.2, 93.6, 86.4), 93.6),
)

# Generalization figure (fig1.generalization-result): the only numbers the text states are for the
# cross-task "push" instruction on LIBERO-Goal ("CLIP-RT* achieves 0% success, while LaDA reaches
# 12.3%"), averaged over training data ratios 0/20/50/100%, 1,000 rollouts with 20 seeds each.
GENERALIZATION: dict[str, dict[str, float]] = {
    "cross_task_push": {"clip_rt": 0.0, "lada": 12.3},
}
GENERALIZATION_RATIOS = (0, 20, 50, 100)

# MimicGen single- vs multi-task figure (fig.mimicgen-generalization-result) on Stack, StackThree,
# Threading: the paper gives no numbers, only that LaDA "benefits substantially from multi-task
# training, whereas CLIP-RT shows only marginal gains".
MIMICGEN_MULTITASK: dict[str, dict[str, float]] = {}
MIMICGEN_MULTITASK_TASKS = ("Stack", "StackThree", "Threading")

# Our variant ids' row names (Variant.label) are the registry's: lada.variants.
