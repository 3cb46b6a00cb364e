"""Benchmark of the sonar mapping: parse + place + map on a simulated dive's ``sonar.bin``.

Usage::

    .venv/bin/python benchmarks/sonar.py                 # makes a 60 s sonar-only dive (seed 1)
    .venv/bin/python benchmarks/sonar.py --dive DIVE     # any dive with sonar.bin + truth/poses.csv
    .venv/bin/python benchmarks/sonar.py --score         # also: accuracy, beam time vs latest pose

Prints a table: beams/s through the parser alone and through parse + place + map (driven as the
pipeline drives it: every camera frame's pose recorded and the beams up to it placed, with the
dive's true poses), the replay speed-up over real time, the time to export the map and write
``cloud.ply``, and the map's memory per million points (voxels hold 28 bytes each whatever
their hits; a million points on the tank's surfaces fill fewer voxels than that).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evls.divefiles import read_sonar_bin  # noqa: E402
from evls.mapping.mapper import MapSettings, SonarMapper  # noqa: E402
from evls.mapping.ply import write_ply  # noqa: E402
from evls.mapping.truth import TruthPoses, dive_mount, make_sonar_dive, map_dive  # noqa: E402
from evls.mapping.voxels import BYTES_PER_VOXEL, VoxelMap  # noqa: E402
from evls.wire.imagenex import ReturnStreamParser  # noqa: E402


def run_mapper(records: list[tuple[float, bytes]], poses: TruthPoses, dive: Path,
               settings: MapSettings) -> tuple[SonarMapper, float]:
    """Parse + place + map, as the pipeline drives it; returns the mapper and the wall time."""
    mapper = SonarMapper(settings, dive_mount(dive))
    frame_t = poses.t
    k = 0
    t0 = time.perf_counter()
    for t, data in records:
        while k < len(frame_t) and frame_t[k] <= t:
            mapper.add_frame_pose(poses.frame_pose(k))
            mapper.place(poses.pose_at, until=float(frame_t[k]))
            k += 1
        mapper.feed(t, data)
    mapper.place(poses.pose_at)
    mapper.flush()
    mapper.map.flush()
    return mapper, time.perf_counter() - t0


def million_points(voxel_m: float) -> tuple[float, int, int]:
    """Insert 10⁶ points on the tank's wall and floor: (seconds, voxels, bytes)."""
    rng = np.random.default_rng(0)
    n = 1_000_000
    a = rng.uniform(0, 2 * np.pi, n)
    wall = rng.uniform(size=n) < 0.6
    r = np.where(wall, 2.5 - np.abs(rng.normal(0, 0.003, n)), np.sqrt(rng.uniform(0, 6.0, n)))
    z = np.where(wall, rng.uniform(-5, 0, n), -5 + np.abs(rng.normal(0, 0.003, n)))
    xyz = np.column_stack([r * np.cos(a), r * np.sin(a), z])
    m = VoxelMap(voxel_m)
    t0 = time.perf_counter()
    for i in range(0, n, 5000):  # in chunks, as beams arrive
        m.insert(xyz[i : i + 5000], 0.5)
    m.flush()
    return time.perf_counter() - t0, m.n_voxels, m.nbytes


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dive", type=Path, help="dive folder (default: make a sonar-only one)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the dive to make")
    ap.add_argument("--duration", type=float, default=60.0, help="length of the dive to make, s")
    ap.add_argument("--repeat", type=int, default=3, help="best of N runs")
    ap.add_argument("--score", action="store_true", help="also score beam-time vs latest pose")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        dive = args.dive or make_sonar_dive(Path(tmp) / "dive", args.seed, args.duration)
        records = read_sonar_bin(dive / "sonar.bin").rows
        poses = TruthPoses.load(dive)
        span = records[-1][0] - records[0][0]

        parse_s = np.inf
        for _ in range(args.repeat):
            parser = ReturnStreamParser()
            t0 = time.perf_counter()
            n_ret = sum(len(parser.feed(t, d)) for t, d in records)
            parse_s = min(parse_s, time.perf_counter() - t0)

        best = None
        for _ in range(args.repeat):
            mapper, wall = run_mapper(records, poses, dive, MapSettings())
            if best is None or wall < best[1]:
                best = (mapper, wall)
        assert best is not None
        mapper, wall = best
        beams = mapper.counters.beams
        t0 = time.perf_counter()
        cloud = mapper.cloud()
        export_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        write_ply(Path(tmp) / "cloud.ply", cloud.xyz, cloud.intensity, cloud.hits)
        ply_s = time.perf_counter() - t0
        ins_s, vox_1m, bytes_1m = million_points(mapper.settings.voxel_m)

        rows = [
            ("dive", f"{dive.name}: {span:.1f} s, {len(records)} socket reads, {beams} beams"),
            ("parse only", f"{n_ret / parse_s:,.0f} returns/s"),
            ("parse + place + map", f"{beams / wall:,.0f} beams/s ({wall:.3f} s)"),
            ("replay speed-up", f"{span / wall:,.0f}x real time (target >= 100x)"),
            ("live rate", f"{beams / span:.1f} beams/s"),
            ("export + speckle", f"{export_s * 1000:.1f} ms for {len(cloud)} points"),
            ("write cloud.ply", f"{ply_s * 1000:.1f} ms"),
            ("map of this dive",
             f"{mapper.map.n_voxels} voxels, {mapper.map.nbytes / 1024:.1f} KiB"),
            ("memory per voxel", f"{BYTES_PER_VOXEL} B = {BYTES_PER_VOXEL} MB per 10^6 voxels"),
            ("10^6 surface points", f"{vox_1m:,} voxels, {bytes_1m / 2**20:.1f} MiB "
                                    f"({ins_s:.2f} s, {1e6 / ins_s:,.0f} points/s)"),
        ]
        width = max(len(k) for k, _ in rows)
        voxel_mm = mapper.settings.voxel_m * 1000
        print(f"{'sonar mapping benchmark':<{width}}  (voxel {voxel_mm:g} mm)")
        print("-" * (width + 50))
        for k, v in rows:
            print(f"{k:<{width}}  {v}")

        if args.score:
            from evls.evaluate_cloud import evaluate_cloud

            print()
            print(f"{'placement':<10} {'points':>7} {'median mm':>10} {'p90 mm':>8} "
                  f"{'p99 mm':>8} {'coverage':>9} {'found':>6}")
            for placement in ("beam_time", "latest"):
                out = Path(tmp) / placement
                out.mkdir()
                m = map_dive(dive, MapSettings(placement=placement), poses=poses)  # type: ignore[arg-type]
                m.write_outputs(out)
                r = evaluate_cloud(out / "cloud.ply", dive)
                d = r["distance_mm"]
                cov = r.get("coverage", {}).get("share")
                deb = r.get("debris", {})
                found = f"{deb.get('found', 0)}/{deb.get('truth', 0)}"
                print(f"{placement:<10} {r['points']:>7} {d['median']:>10.2f} {d['p90']:>8.2f} "
                      f"{d['p99']:>8.2f} {100 * (cov or 0):>8.1f}% {found:>6}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
