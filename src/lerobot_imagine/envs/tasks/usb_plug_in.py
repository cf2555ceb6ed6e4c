"""USBPlugIn: the left arm holds a USB hub, the right arm plugs a USB stick into its port.

The stick lies flat; its 12 × 4.5 mm connector, 16 mm long, goes into a 15 × 7 mm port,
14 mm deep, on the side of the hub that faces the right arm (1.5 mm clearance).
Success: connector 11 mm in.
"""

from __future__ import annotations

from .base import Placement
from .insertion import Hole, InsertionGeometry, InsertionTask


class USBPlugIn(InsertionTask):
    name = "USBPlugIn"
    description = "Hold the USB hub with the left arm and plug the USB stick into its port with the right arm."
    geometry = InsertionGeometry(
        receptacle_half=(0.035, 0.025, 0.025),
        holes=(Hole(0.0, 0.0, 0.0075, 0.0035),),
        hole_depth=0.014,
        vertical=False,
        grip_half=(0.009, 0.022, 0.007),
        tip_half=(0.006, 0.008, 0.00225),
        tip_offsets_u=(0.0,),
        success_depth=0.011,
        port_height=0.017,
        receptacle_mass=0.25,
        part_mass=0.02,
    )
    receptacle_placement = Placement(x=(0.30, 0.34), y=(0.06, 0.10), yaw_deg=(-15.0, 15.0))
    part_placement = Placement(x=(0.26, 0.30), y=(-0.14, -0.10), yaw_deg=(-15.0, 15.0))
