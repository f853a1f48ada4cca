"""The test fixtures a benchmark uses (synthetic bags), taken from the checkout's
``test/support/``: benchmarks run from a checkout (``./run.sh bench``), and the fixtures
stay out of the runtime packages. No rclpy import here."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from types import ModuleType

#: The checkout's test folder (``test/support/`` holds the fixtures).
TEST_DIR = Path(__file__).resolve().parent.parent / "test"


class FixturesMissingError(RuntimeError):
    """The benchmark does not run from a checkout (no ``test/support/``)."""


def fixture(name: str) -> ModuleType:
    """The fixture module ``test/support/<name>.py`` (e.g. ``synthetic``)."""
    if not (TEST_DIR / "support" / f"{name}.py").is_file():
        raise FixturesMissingError(f"no test/support/{name}.py next to {Path(__file__).parent}:"
                                   " run the benchmark from a source checkout")
    if str(TEST_DIR) not in sys.path:
        sys.path.append(str(TEST_DIR))
    return importlib.import_module(f"support.{name}")
