"""The code base stays `ruff` clean (the house style is part of the build)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_clean() -> None:
    ruff = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    paths = [p for p in ("evls", "tests", "benchmarks") if (ROOT / p).is_dir()]
    r = subprocess.run([ruff, "check", *paths], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
