"""Tables 3 and 4 of the paper, side by side with measured results (Markdown). No ROS.

``results[scenario][law]`` is any object with per-joint ``rmse`` and ``mae`` arrays and the
aggregates ``rmse_norm`` (Euclidean norm of the joint RMSEs) and ``mae_max`` (largest joint
MAE), e.g. :class:`delta_control.metrics.TrackingMetrics`. Used by the headless experiment,
the graph experiment and ``delta_analyze``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from delta_experiment.paper import PAPER

LAW_TITLES = {"tdcfos": "TDCFOS", "tdcios": "TDCIOS", "tdc": "TDC"}
SCENARIO_TITLES = {"scenario1": "Scenario 1 (Table 3)", "scenario2": "Scenario 2 (Table 4)"}


def _reduction(baseline: float, candidate: float) -> float:
    return float((1.0 - candidate / baseline) * 100.0) if baseline else float("nan")


def paper_aggregates(scenario: str, law: str) -> tuple[float, float] | None:
    """(RMSE norm, largest MAE) of the paper's table, or None if the paper has no row."""
    row = PAPER.get(scenario, {}).get(law)
    if row is None:
        return None
    return float(np.linalg.norm(row["rmse"])), float(max(row["mae"]))


def format_tables(results: Mapping[str, Mapping[str, Any]], baseline: str = "tdcios",
                  candidate: str = "tdcfos", label: str = "sim") -> str:
    """Markdown tables in the layout of Tables 3/4, measured columns then the paper's."""
    out: list[str] = []
    for scenario, by_law in results.items():
        laws = list(by_law)
        paper_laws = [law for law in ("tdcfos", "tdcios") if law in PAPER.get(scenario, {})]
        head = [f"{LAW_TITLES.get(law, law)} ({label})" for law in laws]
        head += [f"{LAW_TITLES[law]} (paper)" for law in paper_laws]
        out.append(f"### {SCENARIO_TITLES.get(scenario, scenario)}")
        out.append("")
        out.append("| index | joint | " + " | ".join(head) + " |")
        out.append("|---|---|" + "---|" * len(head))
        for metric in ("rmse", "mae"):
            for j in range(3):
                cells = [f"{float(np.asarray(getattr(by_law[law], metric))[j]):.4g}"
                         for law in laws]
                cells += [f"{PAPER[scenario][law][metric][j]:.4g}" for law in paper_laws]
                out.append(f"| {metric.upper()} (rad) | {j + 1} | " + " | ".join(cells) + " |")
        agg_rows = (("RMSE norm", "rmse_norm", 0), ("MAE max", "mae_max", 1))
        for title, attr, index in agg_rows:
            cells = [f"{float(getattr(by_law[law], attr)):.4g}" for law in laws]
            cells += [f"{paper_aggregates(scenario, law)[index]:.4g}" for law in paper_laws]
            out.append(f"| {title} (rad) | all | " + " | ".join(cells) + " |")
        if baseline in by_law and candidate in by_law:
            b, c = by_law[baseline], by_law[candidate]
            line = (f"Reduction {LAW_TITLES.get(candidate, candidate)} vs "
                    f"{LAW_TITLES.get(baseline, baseline)} ({label}): RMSE norm "
                    f"{_reduction(b.rmse_norm, c.rmse_norm):.1f}%, MAE max "
                    f"{_reduction(b.mae_max, c.mae_max):.1f}%, per joint RMSE "
                    + ", ".join(f"{_reduction(bj, cj):.1f}%"
                                for bj, cj in zip(b.rmse, c.rmse, strict=True)))
            pb, pc = paper_aggregates(scenario, baseline), paper_aggregates(scenario, candidate)
            if pb and pc:
                line += (f" | paper: RMSE norm {_reduction(pb[0], pc[0]):.1f}%, "
                         f"MAE max {_reduction(pb[1], pc[1]):.1f}%")
            out.append("")
            out.append(line)
        out.append("")
    return "\n".join(out)
