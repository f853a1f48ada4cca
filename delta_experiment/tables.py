"""Tables 3 and 4 of the paper, side by side with measured results (Markdown). No ROS.

``results[scenario][label]`` is any object with per-joint ``rmse`` and ``mae`` arrays and
the aggregates ``rmse_norm`` (Euclidean norm of the joint RMSEs) and ``mae_max`` (largest
joint MAE), e.g. :class:`delta_control.metrics.TrackingMetrics`; ``label`` is a law variant
of :mod:`delta_experiment.variants` (``tdcfos``, ``tdcios``, ``tdcios_rv``, ...). Used by
the headless experiment, the graph experiment and ``delta_analyze --compare``.

The paper's tables state no unit. They are shown in both readings (docs/control.md, "The
paper's units"): as printed, read as rad, and read as degrees, converted to rad. Under each
table: the reduction of TDCFOS against every other law, and the split of the total
reduction (against ``tdcios_rv``) into the ``ė`` estimator's share and the fractional
order's share.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from delta_experiment.paper import PAPER
from delta_experiment.variants import VARIANTS

SCENARIO_TITLES = {"scenario1": "Scenario 1 (Table 3)", "scenario2": "Scenario 2 (Table 4)"}
#: Paper columns: (reading, factor to rad, title suffix).
PAPER_READINGS = (("rad", 1.0, "paper, as rad"), ("deg", math.pi / 180.0, "paper, as deg → rad"))
#: The sim law each paper law is compared with is the law of the variant.
CANDIDATE = "tdcfos"
DECOMPOSITION = ("tdcios_rv", "tdcios", "tdcfos")


def law_title(label: str) -> str:
    """Column title of a law variant (the label itself if unknown)."""
    return VARIANTS[label].title if label in VARIANTS else label.upper()


def _reduction(baseline: float, candidate: float) -> float:
    return float((1.0 - candidate / baseline) * 100.0) if baseline else float("nan")


def paper_aggregates(scenario: str, law: str) -> tuple[float, float] | None:
    """(RMSE norm, largest MAE) of the paper's table, or None if the paper has no row."""
    row = PAPER.get(scenario, {}).get(law)
    if row is None:
        return None
    return float(np.linalg.norm(row["rmse"])), float(max(row["mae"]))


def decomposition_line(by_law: Mapping[str, Any], label: str = "sim") -> str | None:
    """One line splitting TDCFOS's reduction against ``tdcios_rv`` into the ė estimator's
    share (``tdcios_rv`` → ``tdcios``) and the fractional order's share (``tdcios`` →
    ``tdcfos``), in points of ``tdcios_rv``; None unless all three are present."""
    if not all(law in by_law for law in DECOMPOSITION):
        return None
    parts = []
    for title, attr in (("RMSE norm", "rmse_norm"), ("MAE max", "mae_max")):
        b, i, c = (float(getattr(by_law[law], attr)) for law in DECOMPOSITION)
        parts.append(f"{title} {_reduction(b, c):.1f} % = {(b - i) / b * 100:.1f} points ė "
                     f"estimator + {(i - c) / b * 100:.1f} points fractional order")
    return (f"Split of the reduction of TDCFOS against {law_title(DECOMPOSITION[0])} "
            f"({label}): " + "; ".join(parts) + ".")


def format_tables(results: Mapping[str, Mapping[str, Any]], candidate: str = CANDIDATE,
                  label: str = "sim") -> str:
    """Markdown tables in the layout of Tables 3/4: measured columns, then the paper's in
    both readings; reductions and the decomposition under each table."""
    out: list[str] = []
    for scenario, by_law in results.items():
        laws = list(by_law)
        paper_laws = [law for law in ("tdcfos", "tdcios") if law in PAPER.get(scenario, {})]
        head = [f"{law_title(law)} ({label})" for law in laws]
        head += [f"{law_title(law)} ({title})" for _, _, title in PAPER_READINGS
                 for law in paper_laws]
        out.append(f"### {SCENARIO_TITLES.get(scenario, scenario)}")
        out.append("")
        out.append("| index | joint | " + " | ".join(head) + " |")
        out.append("|---|---|" + "---|" * len(head))
        for metric in ("rmse", "mae"):
            for j in range(3):
                cells = [f"{float(np.asarray(getattr(by_law[law], metric))[j]):.4g}"
                         for law in laws]
                cells += [f"{PAPER[scenario][law][metric][j] * factor:.4g}"
                          for _, factor, _ in PAPER_READINGS for law in paper_laws]
                out.append(f"| {metric.upper()} (rad) | {j + 1} | " + " | ".join(cells) + " |")
        agg_rows = (("RMSE norm", "rmse_norm", 0), ("MAE max", "mae_max", 1))
        for title, attr, index in agg_rows:
            cells = [f"{float(getattr(by_law[law], attr)):.4g}" for law in laws]
            cells += [f"{paper_aggregates(scenario, law)[index] * factor:.4g}"
                      for _, factor, _ in PAPER_READINGS for law in paper_laws]
            out.append(f"| {title} (rad) | all | " + " | ".join(cells) + " |")
        if candidate in by_law:
            out.append("")
            c = by_law[candidate]
            pb, pc = paper_aggregates(scenario, "tdcios"), paper_aggregates(scenario, candidate)
            for baseline in laws:
                if baseline == candidate:
                    continue
                b = by_law[baseline]
                line = (f"Reduction {law_title(candidate)} vs {law_title(baseline)} ({label}): "
                        f"RMSE norm {_reduction(b.rmse_norm, c.rmse_norm):.1f}%, MAE max "
                        f"{_reduction(b.mae_max, c.mae_max):.1f}%, per joint RMSE "
                        + ", ".join(f"{_reduction(bj, cj):.1f}%"
                                    for bj, cj in zip(b.rmse, c.rmse, strict=True)))
                out.append(line)
                out.append("")
            if pb and pc:
                out.append(f"Reduction TDCFOS vs TDCIOS (paper, either reading): RMSE norm "
                           f"{_reduction(pb[0], pc[0]):.1f}%, MAE max "
                           f"{_reduction(pb[1], pc[1]):.1f}%")
                out.append("")
            split = decomposition_line(by_law, label)
            if split:
                out.append(split)
                out.append("")
        out.append("")
    return "\n".join(out)
