"""Rotations and frame conventions (REP-103).

All angles are radians. Rotation matrices map vectors from a child frame into its parent:
``p_map = R_map_base @ p_base + t_map_base``. Euler angles are ZYX (yaw, then pitch, then roll):
``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, the convention of INTERFACES.md §1.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def rot_x(a: float) -> FloatArray:
    """Rotation about +x by ``a`` rad."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> FloatArray:
    """Rotation about +y by ``a`` rad."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> FloatArray:
    """Rotation about +z by ``a`` rad."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> FloatArray:
    """ZYX Euler angles (rad) → rotation matrix ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def matrix_to_rpy(R: FloatArray) -> tuple[float, float, float]:
    """Rotation matrix → ZYX Euler angles ``(roll, pitch, yaw)`` in rad, yaw in (−π, π]."""
    pitch = math.asin(max(-1.0, min(1.0, -float(R[2, 0]))))
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return roll, pitch, yaw


def wrap_angle(a: float | FloatArray) -> float | FloatArray:
    """Wrap an angle (rad) into [−π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def frd_to_flu(
    roll_deg: float, pitch_deg: float, yaw_deg: float, yaw_offset_rad: float = 0.0
) -> tuple[float, float, float]:
    """FRD/NED attitude as vehicles report it (deg) → REP-103 FLU attitude (rad).

    Per INTERFACES.md §5: ``roll_flu = roll``, ``pitch_flu = −pitch``,
    ``yaw_flu = −yaw + offset``, where ``offset`` (rad) is the angle between the IMU's yaw zero
    and the map's +x axis, estimated from vision. Returns ``(roll, pitch, yaw)`` in rad with yaw
    wrapped to [−π, π).
    """
    roll = math.radians(roll_deg)
    pitch = -math.radians(pitch_deg)
    yaw = float(wrap_angle(-math.radians(yaw_deg) + yaw_offset_rad))
    return roll, pitch, yaw


def flu_to_frd(
    roll: float, pitch: float, yaw: float, yaw_offset_rad: float = 0.0
) -> tuple[float, float, float]:
    """Inverse of :func:`frd_to_flu`: FLU (rad) → FRD (deg), yaw in [0, 360)."""
    yaw_deg = math.degrees(yaw_offset_rad - yaw) % 360.0
    return math.degrees(roll), -math.degrees(pitch), yaw_deg


def rpy_matrices(roll: FloatArray, pitch: FloatArray, yaw: FloatArray) -> FloatArray:
    """Vectorised :func:`evls.geometry.rpy_to_matrix`: ``Rz(yaw) Ry(pitch) Rx(roll)``.

    Args:
        roll: (B,) rad.
        pitch: (B,) rad.
        yaw: (B,) rad.

    Returns:
        (B, 3, 3) rotations child → parent.
    """
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.empty((np.size(roll), 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R
