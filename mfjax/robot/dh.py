"""The xArm6's published kinematics as a NumPy reference (standard Denavit-Hartenberg).

From uFactory's "Kinematic and Dynamic Parameters of UFACTORY xArm Series" (xArm6,
standard DH, millimetres converted to metres). This module is independent of the MJCF:
tests compare the MJX forward kinematics of `data/robot/xarm6.xml` against it.
"""

from __future__ import annotations

import numpy as np

A2 = float(np.hypot(0.2845, 0.0535))          # 0.28948866 m
T2_OFFSET = -float(np.arctan(284.5 / 53.5))  # -1.3849179 rad
# Per joint: (theta offset, d, a, alpha).
XARM6_DH = np.array([
    [0.0, 0.267, 0.0, -np.pi / 2],
    [T2_OFFSET, 0.0, A2, 0.0],
    [-T2_OFFSET, 0.0, 0.0775, -np.pi / 2],
    [0.0, 0.3425, 0.0, np.pi / 2],
    [0.0, 0.0, 0.076, -np.pi / 2],
    [0.0, 0.097, 0.0, 0.0],
])
# Published joint ranges, degrees.
XARM6_LIMITS_DEG = np.array([[-360, 360], [-118, 120], [-225, 11], [-360, 360], [-97, 180],
                             [-360, 360]], float)


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """Standard DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha), [4, 4]."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct],
                     [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def dh_forward(q, table=XARM6_DH) -> np.ndarray:
    """Flange pose [4, 4] in the base frame at joint angles q [6] (radians)."""
    t = np.eye(4)
    for qi, (off, d, a, alpha) in zip(np.asarray(q, float), table):
        t = t @ dh_transform(qi + off, d, a, alpha)
    return t
