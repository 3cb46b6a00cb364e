"""Fixtures shared by the fault tests: one short simulated dive per test session."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def small_dive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An 8 s clean dive at 960×540 with truth (simulated once per session; treat as read-only:
    copy it before damaging it)."""
    out = tmp_path_factory.mktemp("small-dive") / "d"
    r = subprocess.run([sys.executable, "-m", "evls", "simulate", "--out", str(out),
                        "--scenario", "clean", "--seed", "8", "--duration", "8", "--size",
                        "960x540"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return out
