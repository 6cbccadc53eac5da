"""Parallel-jaw gripper as fcl boxes, in the TCP frame (see ``cell.GripperGeometry``).

TCP frame: z = approach (palm -> part), x = closing direction, origin midway between the
finger pads. Each finger is a box whose inner face is at x = +/- opening/2, spanning
z in [tip - length, tip] with tip = ``finger_tip_past_tcp``; the palm box sits behind the
fingers (z < tip - length), centred on x = y = 0.
"""
from __future__ import annotations

import fcl
import numpy as np

from ..cell import GripperGeometry


def gripper_boxes(g: GripperGeometry, opening: float) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """[(name, size (3,), centre (3,) in TCP frame)] for palm, left and right finger (m)."""
    fx, fy, fl = g.finger_size
    tip = g.finger_tip_past_tcp
    zc_f = tip - fl / 2
    half = opening / 2 + fx / 2
    px, py, pz = g.palm_size
    zc_p = tip - fl - pz / 2
    return [
        ("palm", np.array([px, py, pz]), np.array([0.0, 0.0, zc_p])),
        ("finger_left", np.array([fx, fy, fl]), np.array([-half, 0.0, zc_f])),
        ("finger_right", np.array([fx, fy, fl]), np.array([half, 0.0, zc_f])),
    ]


def gripper_objects(g: GripperGeometry, T_ref_tcp: np.ndarray, opening: float
                    ) -> list[tuple[str, fcl.CollisionObject]]:
    """fcl objects of the gripper opened to ``opening`` (m) with its TCP at ``T_ref_tcp``
    (4x4, any reference frame ``ref``): [(part name, CollisionObject)]."""
    out = []
    R = T_ref_tcp[:3, :3]
    for name, size, c in gripper_boxes(g, opening):
        t = T_ref_tcp[:3, :3] @ c + T_ref_tcp[:3, 3]
        out.append((name, fcl.CollisionObject(fcl.Box(*size), fcl.Transform(R, t))))
    return out
