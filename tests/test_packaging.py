"""The wheel is complete: built from a copy of the sources (``pip wheel``, as a user's
``pip install .`` would), unpacked, and imported from there alone, the calibration page finds
every file its ``index.html`` loads."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.timeout(240)

_PROBE = """
import json, sys
sys.path.insert(0, sys.argv[1])
import evls.webapp as w
root = w.web_root()
print(json.dumps({"module": w.__file__, "root": str(root),
                  "files": sorted(p.name for p in root.iterdir() if p.is_file())}))
"""


def test_wheel_serves_the_calibration_page(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(ROOT / "evls", src / "evls",
                    ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w",
                        str(tmp_path / "dist"), str(src)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    (wheel,) = (tmp_path / "dist").glob("evls-*.whl")
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)

    r = subprocess.run([sys.executable, "-c", _PROBE, str(site)], capture_output=True,
                       text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    found = json.loads(r.stdout)
    assert Path(found["module"]).is_relative_to(site)  # the wheel's code, not the checkout
    assert Path(found["root"]).is_relative_to(site)
    page = (ROOT / "evls" / "web" / "index.html").read_text()
    wanted = set(re.findall(r'(?:src|href)="/static/([^"]+)"', page))
    assert wanted, "index.html loads no /static/ file: the pattern is out of date"
    assert {"index.html", *wanted} <= set(found["files"])
