"""SocketPlugIn: the left arm holds the socket, the right arm plugs a two-prong plug in.

The plug lies flat with its prongs pointing sideways; the socket's outlet faces the
right arm.  Prongs: 3 × 8 mm, 20 mm long, 18 mm apart; outlet slots 7 × 12 mm, 22 mm
deep (2 mm clearance).  Success: prongs 16 mm in.
"""

from __future__ import annotations

from .base import Placement
from .insertion import Hole, InsertionGeometry, InsertionTask


class SocketPlugIn(InsertionTask):
    name = "SocketPlugIn"
    description = "Hold the socket with the left arm and plug the power plug into it with the right arm."
    geometry = InsertionGeometry(
        receptacle_half=(0.04, 0.035, 0.025),
        holes=(Hole(-0.009, 0.0, 0.0035, 0.006), Hole(0.009, 0.0, 0.0035, 0.006)),
        hole_depth=0.022,
        vertical=False,
        grip_half=(0.015, 0.02, 0.012),
        tip_half=(0.0015, 0.01, 0.004),
        tip_offsets_u=(-0.009, 0.009),
        success_depth=0.016,
        port_height=0.022,
    )
    receptacle_placement = Placement(x=(0.30, 0.34), y=(0.06, 0.10), yaw_deg=(-15.0, 15.0))
    part_placement = Placement(x=(0.26, 0.30), y=(-0.14, -0.10), yaw_deg=(-15.0, 15.0))
