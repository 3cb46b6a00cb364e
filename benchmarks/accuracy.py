"""Accuracy of both pose methods on fresh simulated dives (what the README's table shows).

    python benchmarks/accuracy.py [--scenarios clean naraha tilted occluded] [--seed 1000]
                                  [--duration 60] [--work /tmp/evls-accuracy]

For each scenario: ``evls simulate`` a dive with a seed not used while tuning, ``evls replay`` it
with the ``refractive`` (default) and the ``cube`` (the paper's) method, ``evls evaluate`` both,
and print one table row per method: 3D error mean / p95 / max (mm), inside and below the marker
cube, the fix rate where both LEDs are visible, frames over 100 mm and the yaw error; then the
sonar map's figures for the refractive run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path


def _evls(*args: str) -> None:
    r = subprocess.run([sys.executable, "-m", "evls", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"evls {' '.join(args)} failed:\n{r.stderr}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=["clean", "naraha", "tilted", "occluded"])
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--work", default="/tmp/evls-accuracy")
    a = ap.parse_args()
    work = Path(a.work)
    rows = []
    for k, scenario in enumerate(a.scenarios):
        seed = a.seed + k
        dive = work / f"{scenario}-{seed}"
        if not (dive / "dive.toml").exists():
            _evls("simulate", "--out", str(dive), "--scenario", scenario, "--seed", str(seed),
                  "--duration", str(a.duration), "--force")
        for method in ("refractive", "cube"):
            cfg = work / f"{scenario}-{seed}-{method}.toml"
            cfg.write_text((dive / "config.toml").read_text()
                           + f'\n[pose]\nmethod = "{method}"\n')
            out = work / f"{scenario}-{seed}-{method}"
            _evls("replay", str(dive), "--calib", str(dive / "calib"), "--config", str(cfg),
                  "--out", str(out))
            _evls("evaluate", str(out), "--dive", str(dive))
            ev = json.loads((out / "eval.json").read_text())
            rows.append((scenario, seed, method, ev))
    print(f"{'scenario':<9} {'seed':>5} {'method':<10} {'3D mean':>8} {'p95':>7} {'max':>8} "
          f"{'in cube':>8} {'below':>8} {'fix %':>7} {'fix %*':>7} {'>100mm':>6} {'yaw°':>6}")
    for scenario, seed, method, ev in rows:
        p = ev["poses"]
        print(f"{scenario:<9} {seed:>5} {method:<10} {p['position_3d_mm']['mean']:>8.2f} "
              f"{p['position_3d_mm']['p95']:>7.2f} {p['position_3d_mm']['max']:>8.1f} "
              f"{p['inside_cube_mm']['mean'] or float('nan'):>8.2f} "
              f"{p['below_cube_mm']['mean'] or float('nan'):>8.1f} "
              f"{100 * (p['fix_rate_both_visible'] or 0):>7.2f} "
              f"{100 * (p['fix_rate_both_visible_depth_up'] or 0):>7.2f} "
              f"{p['frames_over_100mm']:>6} "
              f"{p['yaw_deg']['mean']:>6.2f}")
    print("fix %* = outside the simulated serial silence (no depth, so no fix can be had)\n")
    for scenario, seed, method, ev in rows:
        c = ev.get("cloud")
        if method != "refractive" or not c:
            continue
        d = c["distance_mm"]
        cov = c.get("coverage", {})
        print(f"{scenario:<9} {seed:>5} cloud {c['points']} points: point-to-surface median "
              f"{d.get('median')} mm, p90 {d.get('p90')} mm; debris coverage {cov.get('share')} "
              f"of {cov.get('debris_hits')} beam hits")


if __name__ == "__main__":
    main()
