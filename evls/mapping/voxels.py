"""The bounded voxel map: hit count, mean position and mean intensity per voxel.

The map covers the tank (a vertical cylinder, ``map`` frame) and nothing else: a point outside
the cylinder's radius or its ``[floor, surface]`` height band (each widened by ``margin_m``) is
counted and dropped, so no stray echo — a multipath ghost beyond the surface, a point placed with
a wrong pose — can grow the map. Inside, voxels are stored sparsely (only the occupied ones: a
sorted array of linear voxel indices and per-voxel sums), with a hard cap on their number; the
memory is therefore bounded by ``min(max_voxels, voxels in the tank)``, about
:data:`BYTES_PER_VOXEL` bytes each.

Points are staged and merged into the sorted arrays in batches (``np.unique`` + ``np.bincount``),
so insertion costs O(1) amortised per point with no Python loop. A voxel's exported point is the
mean of its hits, not its centre, which keeps the sub-voxel accuracy of the sonar's ranges.

**Speckle.** On export, a voxel with fewer than ``keep_hits`` hits is kept only if at least
``min_neighbours`` other occupied voxels lie within ``speckle_radius_m`` of it (mean points):
the scan draws surfaces as lines of points a few cm apart, a spurious echo in mid-water is alone.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

__all__ = ["BYTES_PER_VOXEL", "CHECKPOINT_FORMAT", "NewVoxels", "SpeckleSettings", "TankBounds",
           "VoxelCloud",
           "VoxelMap"]

FloatArray = npt.NDArray[np.float64]

#: Memory per stored voxel: int64 key, uint32 hits, 3 float32 offset sums, float32 intensity sum.
BYTES_PER_VOXEL: Final = 8 + 4 + 12 + 4

#: Written into every checkpoint; :meth:`VoxelMap.load` refuses any other.
CHECKPOINT_FORMAT: Final = "evls-voxel-map-1"


@dataclass(frozen=True)
class TankBounds:
    """The region the map covers: a vertical cylinder in ``map``.

    Attributes:
        radius_m: Tank radius, m.
        depth_m: Floor at ``z = −depth_m``, m (the surface is z = 0).
        center_xy: Tank axis in ``map``, m.
        margin_m: Tolerance outside the walls, floor and surface, m.
    """

    radius_m: float = 2.5
    depth_m: float = 5.0
    center_xy: tuple[float, float] = (0.0, 0.0)
    margin_m: float = 0.05

    def inside(self, xyz: FloatArray) -> npt.NDArray[np.bool_]:
        """Which points (N, 3) lie in the cylinder widened by the margin."""
        dx = xyz[:, 0] - self.center_xy[0]
        dy = xyz[:, 1] - self.center_xy[1]
        r = self.radius_m + self.margin_m
        z = xyz[:, 2]
        # NaN compares False, so a NaN point is outside.
        return (dx * dx + dy * dy <= r * r) & (z >= -self.depth_m - self.margin_m) & (
            z <= self.margin_m)


@dataclass(frozen=True)
class SpeckleSettings:
    """Which voxels count as isolated speckle on export.

    Attributes:
        keep_hits: A voxel with at least this many hits is always kept.
        min_neighbours: Otherwise, at least this many other occupied voxels must lie within
            ``radius_m`` (0 disables the filter).
        radius_m: Neighbourhood radius, m (between the mean points).
    """

    keep_hits: int = 3
    min_neighbours: int = 1
    radius_m: float = 0.1


@dataclass(frozen=True)
class VoxelCloud:
    """The exported map: one point per kept voxel.

    Attributes:
        xyz: (N, 3) mean of the voxel's hits, ``map``, m.
        intensity: (N,) mean echo strength of those hits, 0–1.
        hits: (N,) number of hits.
    """

    xyz: FloatArray
    intensity: FloatArray
    hits: npt.NDArray[np.uint32]

    def __len__(self) -> int:
        return int(self.hits.size)


class VoxelMap:
    """A sparse voxel grid over the tank, with a hard cap on the number of voxels.

    Attributes:
        voxel_m: Voxel edge, m.
        bounds: The covered region.
        max_voxels: Hard cap (new voxels beyond it are dropped; existing ones keep counting).
        points_in: Points offered to :meth:`insert`.
        points_outside: Of those, dropped for lying outside the bounds (or NaN).
        points_capped: Dropped because they would have needed a voxel beyond the cap.
    """

    def __init__(self, voxel_m: float = 0.02, bounds: TankBounds | None = None,
                 max_voxels: int = 4_000_000, stage_points: int = 65536) -> None:
        """Create an empty map.

        Args:
            voxel_m: Voxel edge, m.
            bounds: The covered region (default: the 5 m tank on the map axis).
            max_voxels: Hard cap on stored voxels (also capped at the number of voxels in the
                bounding box of the bounds).
            stage_points: Points buffered before they are merged into the sorted arrays.
        """
        if not voxel_m > 0:
            raise ValueError(f"voxel_m must be positive, got {voxel_m}")
        self.voxel_m = float(voxel_m)
        self.bounds = bounds or TankBounds()
        b = self.bounds
        half = b.radius_m + b.margin_m
        self._lo = np.array([b.center_xy[0] - half, b.center_xy[1] - half,
                             -b.depth_m - b.margin_m])
        hi = np.array([b.center_xy[0] + half, b.center_xy[1] + half, b.margin_m])
        self._dims = np.maximum(np.ceil((hi - self._lo) / self.voxel_m).astype(np.int64), 1)
        self.max_voxels = int(min(max_voxels, int(np.prod(self._dims))))
        self._stage_cap = max(1, int(stage_points))
        self.points_in = 0
        self.points_outside = 0
        self.points_capped = 0
        self._keys = np.zeros(0, np.int64)
        self._hits = np.zeros(0, np.uint32)
        self._off = np.zeros((0, 3), np.float32)  # sum of (point − voxel corner), m
        self._isum = np.zeros(0, np.float32)
        self._stage: list[tuple[npt.NDArray[np.int64], npt.NDArray[np.float32],
                                npt.NDArray[np.float32]]] = []
        self._staged = 0

    # ------------------------------------------------------------------ insertion
    def insert(self, xyz: npt.ArrayLike, intensity: npt.ArrayLike) -> int:
        """Add points to the map.

        Args:
            xyz: (N, 3) points, ``map``, m.
            intensity: (N,) echo strength of each, 0–1 (or a scalar).

        Returns:
            How many were inside the bounds (staged for merging).
        """
        p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        n = len(p)
        self.points_in += n
        if n == 0:
            return 0
        inten = np.broadcast_to(np.asarray(intensity, dtype=np.float32), (n,))
        ok = self.bounds.inside(p)
        self.points_outside += int(n - ok.sum())
        p, inten = p[ok], inten[ok]
        if len(p) == 0:
            return 0
        rel = (p - self._lo) / self.voxel_m
        idx = np.clip(np.floor(rel).astype(np.int64), 0, self._dims - 1)
        keys = (idx[:, 0] * self._dims[1] + idx[:, 1]) * self._dims[2] + idx[:, 2]
        off = ((rel - idx) * self.voxel_m).astype(np.float32)
        self._stage.append((keys, off, np.ascontiguousarray(inten, dtype=np.float32)))
        self._staged += len(keys)
        if self._staged >= self._stage_cap:
            self.flush()
        return len(keys)

    def flush(self) -> None:
        """Merge the staged points into the voxel arrays."""
        if not self._stage:
            return
        keys = np.concatenate([s[0] for s in self._stage])
        off = np.concatenate([s[1] for s in self._stage])
        inten = np.concatenate([s[2] for s in self._stage])
        self._stage.clear()
        self._staged = 0
        uk, inv = np.unique(keys, return_inverse=True)
        m = len(uk)
        hits = np.bincount(inv, minlength=m).astype(np.uint32)
        osum = np.stack([np.bincount(inv, weights=off[:, j], minlength=m) for j in range(3)],
                        axis=1).astype(np.float32)
        isum = np.bincount(inv, weights=inten, minlength=m).astype(np.float32)

        pos = np.searchsorted(self._keys, uk)
        found = np.zeros(m, bool)
        inb = pos < len(self._keys)
        found[inb] = self._keys[pos[inb]] == uk[inb]
        # Existing voxels: the keys are unique, so plain fancy-indexed adds are exact.
        ex = pos[found]
        self._hits[ex] += hits[found]
        self._off[ex] += osum[found]
        self._isum[ex] += isum[found]

        new = ~found
        room = self.max_voxels - len(self._keys)
        n_new = int(new.sum())
        if n_new > room:
            # Beyond the cap: keep the new voxels with the most hits, drop the rest.
            cand = np.flatnonzero(new)
            order = np.argsort(-hits[cand].astype(np.int64), kind="stable")
            drop = cand[order[max(room, 0):]]
            self.points_capped += int(hits[drop].sum())
            new[drop] = False
        if new.any():
            at = pos[new]
            self._keys = np.insert(self._keys, at, uk[new])
            self._hits = np.insert(self._hits, at, hits[new])
            self._off = np.insert(self._off, at, osum[new], axis=0)
            self._isum = np.insert(self._isum, at, isum[new])

    # ------------------------------------------------------------------ queries
    @property
    def n_voxels(self) -> int:
        """Occupied voxels (after merging what is staged)."""
        self.flush()
        return int(self._keys.size)

    @property
    def nbytes(self) -> int:
        """Memory held by the voxel arrays and the staging buffer, bytes."""
        staged = sum(s[0].nbytes + s[1].nbytes + s[2].nbytes for s in self._stage)
        return int(self._keys.nbytes + self._hits.nbytes + self._off.nbytes
                   + self._isum.nbytes + staged)

    def voxel_centres(self) -> FloatArray:
        """(V, 3) centres of the occupied voxels, ``map``, m (sorted by key)."""
        self.flush()
        return self._corners() + 0.5 * self.voxel_m

    def _corners(self) -> FloatArray:
        k = self._keys
        nz, ny = self._dims[2], self._dims[1]
        iz = k % nz
        iy = (k // nz) % ny
        ix = k // (nz * ny)
        return self._lo + np.stack([ix, iy, iz], axis=1) * self.voxel_m

    def export(self, speckle: SpeckleSettings | None = None) -> VoxelCloud:
        """The map as points: mean of each voxel's hits, mean intensity, hit count.

        Args:
            speckle: Speckle filter (default :class:`SpeckleSettings`); ``None`` fields or
                ``min_neighbours = 0`` export every voxel.

        Returns:
            The kept voxels, in key order.
        """
        self.flush()
        s = speckle or SpeckleSettings()
        hits = self._hits.copy()
        if hits.size == 0:
            return VoxelCloud(np.zeros((0, 3)), np.zeros(0), hits)
        xyz = self._corners() + self._off.astype(np.float64) / hits[:, None]
        inten = self._isum.astype(np.float64) / hits
        keep = self.not_speckle(xyz, hits, s)
        return VoxelCloud(xyz[keep], inten[keep], hits[keep])

    @staticmethod
    def not_speckle(xyz: FloatArray, hits: npt.NDArray[np.uint32],
                    s: SpeckleSettings) -> npt.NDArray[np.bool_]:
        """Which voxels survive the speckle filter.

        Args:
            xyz: (V, 3) voxel points, m.
            hits: (V,) hit counts.
            s: The filter.

        Returns:
            (V,) bool.
        """
        keep = np.ones(len(hits), bool)
        if s.min_neighbours <= 0 or len(hits) == 0:
            return keep
        weak = hits < s.keep_hits
        if not weak.any():
            return keep
        if len(hits) <= s.min_neighbours:
            keep[weak] = False
            return keep
        tree = cKDTree(xyz)
        # The k-th nearest (k = min_neighbours + 1, the voxel itself being the first) within the
        # radius: a bounded query, cheap however dense the surface.
        k = s.min_neighbours + 1
        dist, _ = tree.query(xyz[weak], k=k, distance_upper_bound=s.radius_m)
        dist = np.asarray(dist).reshape(-1, k)
        keep[weak] = np.isfinite(dist[:, -1])
        return keep

    # ------------------------------------------------------------------ checkpoint
    def save(self, path: Path | str) -> int:
        """Write the map to ``path`` (``.npz``) atomically: a crash leaves the old file or the
        new one, never half of one.

        The staged points are saved as they are, not merged first: merging changes the order of
        the float32 sums, and a live run's map must stay bit-identical to its replay's.

        Args:
            path: The checkpoint file (its folder must exist).

        Returns:
            Bytes written.
        """
        path = Path(path)
        stage = self._stage
        b = self.bounds
        arrays = {
            "format": np.array(CHECKPOINT_FORMAT),
            "voxel_m": np.array(self.voxel_m),
            "bounds": np.array([b.radius_m, b.depth_m, b.center_xy[0], b.center_xy[1],
                                b.margin_m]),
            "max_voxels": np.array(self.max_voxels),
            "counts": np.array([self.points_in, self.points_outside, self.points_capped]),
            "keys": self._keys, "hits": self._hits, "off": self._off, "isum": self._isum,
            "stage_keys": np.concatenate([x[0] for x in stage]) if stage else np.zeros(0,
                                                                                    np.int64),
            "stage_off": np.concatenate([x[1] for x in stage]) if stage else np.zeros(
                (0, 3), np.float32),
            "stage_i": np.concatenate([x[2] for x in stage]) if stage else np.zeros(
                0, np.float32),
        }
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())  # on disk before it takes the name: a power cut is a crash too
            size = f.tell()
        os.replace(tmp, path)
        return size

    @classmethod
    def load(cls, path: Path | str) -> VoxelMap:
        """Read a map written by :meth:`save`.

        Args:
            path: The checkpoint file.

        Returns:
            The map, as it was when saved (staged points merged).

        Raises:
            ValueError: If the file is not a readable EVLS map checkpoint (names the file).
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["format"]) != CHECKPOINT_FORMAT:
                    raise ValueError(f"format {str(z['format'])!r}")
                d = {k: z[k] for k in z.files}
        except (OSError, KeyError, ValueError, EOFError) as exc:
            raise ValueError(f"{path}: not an EVLS map checkpoint ({exc})") from None
        r, depth, cx, cy, margin = (float(v) for v in d["bounds"])
        m = cls(float(d["voxel_m"]), TankBounds(r, depth, (cx, cy), margin),
                int(d["max_voxels"]))
        keys, hits = d["keys"].astype(np.int64), d["hits"].astype(np.uint32)
        off, isum = d["off"].astype(np.float32), d["isum"].astype(np.float32)
        n = len(keys)
        if not (len(hits) == len(off) == len(isum) == n and off.shape == (n, 3)
                and (n < 2 or bool(np.all(np.diff(keys) > 0)))):
            raise ValueError(f"{path}: not an EVLS map checkpoint (inconsistent voxel arrays)")
        m._keys, m._hits, m._off, m._isum = keys, hits, off, isum
        m.points_in, m.points_outside, m.points_capped = (int(v) for v in d["counts"])
        if len(d["stage_keys"]):
            m._stage.append((d["stage_keys"].astype(np.int64), d["stage_off"].astype(np.float32),
                             d["stage_i"].astype(np.float32)))
            m._staged = len(d["stage_keys"])
            m.flush()
        return m

    def stats(self) -> dict[str, int | float]:
        """Counters for ``summary.json``."""
        return {
            "voxels": self.n_voxels,
            "voxel_m": self.voxel_m,
            "max_voxels": self.max_voxels,
            "points_in": self.points_in,
            "points_outside": self.points_outside,
            "points_capped": self.points_capped,
            "map_bytes": self.nbytes,
            "map_mb": round(self.nbytes / 2**20, 3),
        }


class NewVoxels:
    """Which points fall into a voxel no earlier point fell into: the live display's dedup.

    A dense bit per voxel over the bounds' box (2 MB for the 5 m tank at 2 cm), so a batch costs
    O(batch) whatever has been seen before — unlike the map's sorted arrays, which are merged
    in large batches precisely because a merge costs O(map). A voxel edge so fine that the bits
    would pass :attr:`MAX_BYTES` is doubled until they fit (the display is then coarser than
    the map, never bigger than it).

    Attributes:
        voxel_m: The voxel edge used, m (``voxel_m`` given, or coarser).
        bounds: The region; points outside it are never new (the map drops them too).
        count: Voxels seen so far.
    """

    MAX_BYTES: Final = 64 * 2**20

    def __init__(self, voxel_m: float, bounds: TankBounds) -> None:
        """Nothing seen yet.

        Args:
            voxel_m: Voxel edge, m (> 0).
            bounds: The map's bounds.
        """
        b = bounds
        half = b.radius_m + b.margin_m
        self.bounds = b
        self._lo = np.array([b.center_xy[0] - half, b.center_xy[1] - half,
                             -b.depth_m - b.margin_m])
        size = np.array([2 * half, 2 * half, b.depth_m + 2 * b.margin_m])
        v = float(voxel_m)
        while True:
            dims = np.maximum(np.ceil(size / v).astype(np.int64), 1)
            if int(np.prod(dims)) <= 8 * self.MAX_BYTES:
                break
            v *= 2.0
        self.voxel_m = v
        self._dims = dims
        self._bits = np.zeros((int(np.prod(dims)) + 7) // 8, np.uint8)
        self.count = 0

    def first_hits(self, xyz: npt.NDArray[np.floating]) -> npt.NDArray[np.intp]:
        """Mark the voxels of ``xyz`` seen; return the indices of the points that were first into
        a voxel (in order: the earliest point of each new voxel).

        Args:
            xyz: (N, 3) points, ``map``, m.

        Returns:
            Indices into ``xyz``, ascending.
        """
        p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        inside = np.flatnonzero(self.bounds.inside(p))
        if len(inside) == 0:
            return inside
        idx = np.clip(np.floor((p[inside] - self._lo) / self.voxel_m).astype(np.int64), 0,
                      self._dims - 1)
        keys = (idx[:, 0] * self._dims[1] + idx[:, 1]) * self._dims[2] + idx[:, 2]
        uk, first = np.unique(keys, return_index=True)  # the first point of each voxel
        byte, bit = uk >> 3, (1 << (uk & 7)).astype(np.uint8)
        new = (self._bits[byte] & bit) == 0
        np.bitwise_or.at(self._bits, byte[new], bit[new])  # .at: several bits of one byte
        self.count += int(new.sum())
        return np.sort(inside[first[new]])


def voxels_in_tank(voxel_m: float, bounds: TankBounds) -> int:
    """Voxels of edge ``voxel_m`` in the widened tank cylinder (an upper bound of the map)."""
    r = bounds.radius_m + bounds.margin_m
    h = bounds.depth_m + 2 * bounds.margin_m
    return math.ceil(math.pi * r * r * h / voxel_m**3)
