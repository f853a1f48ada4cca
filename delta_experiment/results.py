"""Writing experiment results: JSON, CSV and the Markdown tables, into one run folder."""

from __future__ import annotations

import csv
import datetime as dt
import json
import platform
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from delta_experiment.paper import PAPER
from delta_experiment.tables import format_tables


def new_run_dir(root: str | Path = "runs", prefix: str = "run") -> Path:
    """A fresh folder ``root/<prefix>-YYYYmmdd-HHMMSS[-n]`` (never reuses one)."""
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{prefix}-{stamp}"
    path, n = base, 1
    while path.exists():
        n += 1
        path = Path(f"{base}-{n}")
    path.mkdir(parents=True)
    return path


def metrics_to_dict(m: Any) -> dict[str, Any]:
    return {"rmse": [float(x) for x in m.rmse], "mae": [float(x) for x in m.mae],
            "rmse_norm": float(m.rmse_norm), "mae_max": float(m.mae_max)}


def write_results(run_dir: Path, results: Mapping[str, Mapping[str, Any]],
                  extra: Mapping[str, Any] | None = None, label: str = "sim") -> str:
    """Write results.json, results.csv and tables.md; return the Markdown text."""
    table = format_tables(results, label=label)
    payload = {
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "machine": {"cpu": platform.processor() or platform.machine(),
                    "python": platform.python_version()},
        "results": {s: {law: metrics_to_dict(m) for law, m in by.items()}
                    for s, by in results.items()},
        "paper": PAPER,
        **(dict(extra) if extra else {}),
    }
    (run_dir / "results.json").write_text(json.dumps(payload, indent=2, default=_jsonable))
    with (run_dir / "results.csv").open("w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(["scenario", "law", "source", "metric", "joint_1", "joint_2", "joint_3",
                         "aggregate"])
        for scenario, by_law in results.items():
            for law, m in by_law.items():
                writer.writerow([scenario, law, label, "rmse", *np.round(m.rmse, 6),
                                 round(float(m.rmse_norm), 6)])
                writer.writerow([scenario, law, label, "mae", *np.round(m.mae, 6),
                                 round(float(m.mae_max), 6)])
            for law, row in PAPER.get(scenario, {}).items():
                writer.writerow([scenario, law, "paper", "rmse", *row["rmse"],
                                 round(float(np.linalg.norm(row["rmse"])), 6)])
                writer.writerow([scenario, law, "paper", "mae", *row["mae"], max(row["mae"])])
    (run_dir / "tables.md").write_text(table + "\n")
    return table


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)
