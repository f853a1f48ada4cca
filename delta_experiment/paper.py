"""The paper's published results (Tables 3 and 4), as READING-NOTES.md transcribes them.

Units are not stated in the paper (rad assumed). Table 3 prints TDCIOS joint-1 MAE as
0.012, below its own RMSE (impossible); 0.12 is the likely value and is used here, flagged.
"""

from __future__ import annotations

#: PAPER[scenario][law] = {"rmse": (j1, j2, j3), "mae": (j1, j2, j3)}
PAPER: dict[str, dict[str, dict[str, tuple[float, float, float]]]] = {
    "scenario1": {
        "tdcfos": {"rmse": (0.0143, 0.0158, 0.01), "mae": (0.058, 0.097, 0.07)},
        "tdcios": {"rmse": (0.0295, 0.0271, 0.0241), "mae": (0.12, 0.12, 0.158)},
    },
    "scenario2": {
        "tdcfos": {"rmse": (0.011, 0.01, 0.007), "mae": (0.117, 0.079, 0.137)},
        "tdcios": {"rmse": (0.017, 0.032, 0.015), "mae": (0.1643, 0.2063, 0.2523)},
    },
}

#: Values changed from the printed tables, with the reason.
CORRECTIONS = {
    ("scenario1", "tdcios", "mae", 0): "printed 0.012 (below its RMSE 0.0295); 0.12 used",
}

#: Headline reductions of the abstract (TDCFOS against TDCIOS), percent.
ABSTRACT_REDUCTIONS = {
    "scenario1": {"rmse": 49.0, "mae": 38.0},
    "scenario2": {"rmse": 50.5, "mae": 45.5},
}
