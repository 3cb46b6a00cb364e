"""The bounded voxel map (evls.mapping.voxels)."""

from __future__ import annotations

import numpy as np
import pytest

from evls.mapping.voxels import BYTES_PER_VOXEL, SpeckleSettings, TankBounds, VoxelMap

NO_SPECKLE = SpeckleSettings(min_neighbours=0)


def tank_points(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points on the wall and the floor of the 5 m tank, with intensities."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 2 * np.pi, n)
    wall = rng.uniform(size=n) < 0.5
    r = np.where(wall, 2.5 - rng.uniform(0, 0.01, n), np.sqrt(rng.uniform(0, 2.4**2, n)))
    z = np.where(wall, rng.uniform(-5, 0, n), -5 + rng.uniform(0, 0.01, n))
    return np.column_stack([r * np.cos(a), r * np.sin(a), z]), rng.uniform(0.1, 1.0, n)


def test_incremental_insertion_equals_batch() -> None:
    xyz, inten = tank_points(20_000)
    batch = VoxelMap(0.02)
    batch.insert(xyz, inten)
    inc = VoxelMap(0.02, stage_points=1000)  # merges many times on the way
    for k in range(0, len(xyz), 137):
        inc.insert(xyz[k : k + 137], inten[k : k + 137])
    a, b = batch.export(NO_SPECKLE), inc.export(NO_SPECKLE)
    assert len(a) == len(b) > 10_000
    np.testing.assert_array_equal(a.hits, b.hits)
    np.testing.assert_allclose(a.xyz, b.xyz, atol=1e-6)
    np.testing.assert_allclose(a.intensity, b.intensity, atol=1e-6)
    assert a.hits.sum() == len(xyz)


def test_points_outside_the_tank_grow_nothing() -> None:
    m = VoxelMap(0.02)
    rng = np.random.default_rng(1)
    far = rng.uniform(-50, 50, (50_000, 3))
    far = far[np.hypot(far[:, 0], far[:, 1]) > 2.6]
    before = m.nbytes
    m.insert(far, 1.0)
    # Beyond the surface (a multipath ghost) and below the floor: outside too.
    m.insert([[0.0, 0.0, 0.3], [0.0, 0.0, -5.3], [np.nan, 0.0, -1.0]], 1.0)
    assert m.n_voxels == 0
    assert m.nbytes == before
    assert m.points_outside == len(far) + 3


def test_hard_cap_on_voxels() -> None:
    m = VoxelMap(0.02, max_voxels=10)
    xyz = np.column_stack([np.arange(100) * 0.04 - 2.0, np.zeros(100), np.full(100, -1.0)])
    m.insert(xyz, 1.0)
    assert m.n_voxels == 10
    assert m.points_capped == 90
    assert m.nbytes <= 10 * BYTES_PER_VOXEL
    # Existing voxels keep counting once the cap is reached.
    m.insert(m.export(NO_SPECKLE).xyz, 1.0)
    assert m.export(NO_SPECKLE).hits.sum() == 20


def test_memory_is_bounded_by_the_tank() -> None:
    m = VoxelMap(0.5)  # coarse: the whole tank holds few voxels
    xyz, inten = tank_points(200_000, seed=2)
    m.insert(xyz, inten)
    m.insert(np.random.default_rng(3).uniform([-2.5, -2.5, -5], [2.5, 2.5, 0], (200_000, 3)), 1)
    assert m.n_voxels <= m.max_voxels <= 11 * 11 * 11
    assert m.nbytes <= m.max_voxels * BYTES_PER_VOXEL


def test_speckle_removes_an_isolated_voxel_keeps_a_patch() -> None:
    m = VoxelMap(0.02)
    g = np.arange(10) * 0.02 + 0.005
    gx, gy = np.meshgrid(g, g)
    patch = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, -4.99)])
    m.insert(patch, 0.5)
    m.insert([[-1.5, 1.0, -2.0]], 0.9)  # a fish: one hit, nothing near
    kept = m.export(SpeckleSettings(keep_hits=3, min_neighbours=1, radius_m=0.1))
    assert len(kept) == 100
    assert np.all(np.abs(kept.xyz[:, 0] - (-1.5)) > 0.5)
    assert len(m.export(NO_SPECKLE)) == 101
    # A voxel hit often enough is kept even alone (it is not speckle but a small object).
    m.insert([[-1.5, 1.0, -2.0]] * 2, 0.9)
    assert len(m.export(SpeckleSettings(keep_hits=3, min_neighbours=1, radius_m=0.1))) == 101


def test_export_is_the_mean_of_the_hits_not_the_centre() -> None:
    m = VoxelMap(0.02, TankBounds())
    pts = np.array([[0.101, 0.203, -1.011], [0.103, 0.205, -1.013], [0.105, 0.201, -1.015]])
    m.insert(pts, [0.2, 0.4, 0.9])
    c = m.export(NO_SPECKLE)
    assert len(c) == 1 and c.hits[0] == 3
    np.testing.assert_allclose(c.xyz[0], pts.mean(axis=0), atol=1e-6)
    assert c.intensity[0] == pytest.approx(0.5, abs=1e-6)
    centre = m.voxel_centres()[0]
    assert np.linalg.norm(centre - c.xyz[0]) > 0.003  # the centre would be off


def test_stats_and_validation() -> None:
    m = VoxelMap(0.02)
    m.insert([[0.0, 0.0, -1.0]], 1.0)
    s = m.stats()
    assert s["voxels"] == 1 and s["points_in"] == 1 and s["map_bytes"] == BYTES_PER_VOXEL
    with pytest.raises(ValueError):
        VoxelMap(0.0)


def test_new_voxels_each_voxel_once() -> None:
    """The viewer's dedup: the first point into each voxel, within a batch and across batches;
    nothing outside the map's bounds; a grid too fine to hold in bits is coarsened."""
    from evls.mapping.voxels import NewVoxels, TankBounds

    bounds = TankBounds(2.5, 5.0)
    nv = NewVoxels(0.02, bounds)
    assert nv.voxel_m == 0.02
    a = np.array([[0.001, 0.001, -1.001], [0.005, 0.005, -1.005],  # same voxel: first only
                  [0.5, 0.5, -2.0], [9.0, 0.0, -1.0]])  # a new one; one outside the tank
    np.testing.assert_array_equal(nv.first_hits(a), [0, 2])
    b = np.array([[0.5, 0.5, -2.0], [0.003, 0.003, -1.003], [1.0, 1.0, -3.0]])
    np.testing.assert_array_equal(nv.first_hits(b), [2])  # the others were seen before
    assert nv.count == 3
    assert len(nv.first_hits(np.zeros((0, 3)))) == 0
    fine = NewVoxels(0.002, bounds)  # 2550³ bits would be 2 GB
    assert fine.voxel_m > 0.002 and fine._bits.nbytes <= NewVoxels.MAX_BYTES
