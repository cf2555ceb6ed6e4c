"""PegInHole: the left arm holds a block, the right arm inserts a round peg from above.

Peg: 20 mm diameter, 40 mm long with a rounded nose, under a 12 mm grip cap, standing
upright.  Hole: 24 mm square, 22 mm deep (2 mm clearance).  Success: peg 16 mm in.
"""

from __future__ import annotations

from .base import Placement
from .insertion import Hole, InsertionGeometry, InsertionTask


class PegInHole(InsertionTask):
    name = "PegInHole"
    description = "Hold the block with the left arm and insert the peg into its hole with the right arm."
    geometry = InsertionGeometry(
        receptacle_half=(0.045, 0.07, 0.015),
        holes=(Hole(0.0, -0.025, 0.012, 0.012),),
        hole_depth=0.022,
        vertical=True,
        grip_half=(0.01, 0.01, 0.006),
        tip_half=(0.01, 0.01, 0.02),
        tip_offsets_u=(0.0,),
        success_depth=0.016,
        round_tip=True,
        hold_point=(0.0, 0.045),
    )
    receptacle_placement = Placement(x=(0.30, 0.34), y=(0.01, 0.04), yaw_deg=(-20.0, 20.0))
    part_placement = Placement(x=(0.24, 0.28), y=(-0.14, -0.10), yaw_deg=(-20.0, 20.0))
