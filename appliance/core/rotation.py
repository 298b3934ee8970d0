"""Gravity alignment by Rodrigues' formula (paper eqs. 5-8) and the camera tilt / roll read off the bed normal.

The paper's eq. 7, ``R = I + [v]x + [v]x² (1 - c)/s²`` with ``v = n x t``, ``c = n·t``, ``s = |v|``, is
Rodrigues' formula written with the unnormalised axis. Substituting ``v = s k`` (``k`` the unit axis)
gives ``R = I + s K + (1 - c) K²`` with ``K = [k]x``: the same matrix, but evaluated without the ``1/s²``
that loses all precision as ``n`` approaches ``±t``. With ``k`` normalised, ``R`` is orthonormal with
det +1 to rounding for every input; the two exact degenerate cases are handled on their own:
parallel (``R = I``) and anti-parallel (rotation by π about any axis perpendicular to ``n``).
"""

import math

import numpy as np

GRAVITY_UP = (0.0, -1.0, 0.0)  # the paper's target v_target: camera y points down, so "up" is -y


def _unit(vec, name):
    a = np.asarray(vec, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"`{name}` must be a finite 3-vector, got {vec!r}")
    nrm = float(np.linalg.norm(a))
    if nrm < 1e-12:
        raise ValueError(f"`{name}` must be non-zero, got {vec!r}")
    return a / nrm


def skew(v):
    """Cross-product matrix ``[v]x`` (3, 3) such that ``[v]x @ w == v x w``."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_to_gravity(normal, target=GRAVITY_UP):
    """Rotation that maps the unit bed normal onto the gravity-up axis (paper eqs. 5-8).

    Parameters
    ----------
    normal : array-like (3,), any non-zero length (normalised here, eq. 5), camera frame.
    target : array-like (3,), default ``(0, -1, 0)``: "up" in the paper's rectified frame.

    Returns
    -------
    R : ndarray (3, 3) float64, orthonormal, det +1, with ``R @ n̂ = t̂``; apply as
        ``P_corrected = R @ P_raw`` (eq. 8).
    """
    n = _unit(normal, "normal")
    t = _unit(target, "target")
    v = np.cross(n, t)
    s = float(np.linalg.norm(v))
    c = float(np.dot(n, t))
    if s < 1e-15:
        if c > 0:
            return np.eye(3)
        # Anti-parallel: any axis perpendicular to n works; take n x (the basis vector least aligned with n).
        e = np.zeros(3)
        e[int(np.argmin(np.abs(n)))] = 1.0
        k = np.cross(n, e)
        k /= np.linalg.norm(k)
        return 2.0 * np.outer(k, k) - np.eye(3)
    K = skew(v / s)
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def tilt_roll_deg(normal):
    """Camera tilt and roll relative to the bed, from the bed normal (unit, toward the camera).

    Parameters
    ----------
    normal : array-like (3,), camera frame, pointing from the bed toward the camera (up).

    Returns
    -------
    tilt_deg : float, degrees
        Angle between the optical axis (+z) and the downward bed normal: 0 = looking straight down at the
        bed, 90 = looking horizontally.
    roll_deg : float, degrees
        Rotation about the optical axis of the image's "down" (+y) away from the downward normal's projection
        onto the image plane; positive when gravity appears toward image right (+x). 0 when the tilt is
        below 0.01° (roll is undefined for a camera looking straight down).
    """
    n = _unit(normal, "normal")
    g = -n  # gravity direction if the bed is level
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(g[2])))))
    if math.hypot(g[0], g[1]) < math.sin(math.radians(0.01)):
        return tilt, 0.0
    return tilt, math.degrees(math.atan2(float(g[0]), float(g[1])))


def angle_between_deg(a, b):
    """Angle in degrees between two 3-vectors (robust near 0 and 180°: atan2 of |a x b| and a·b)."""
    a = _unit(a, "a")
    b = _unit(b, "b")
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(np.dot(a, b))))
