"""LeRobot policy types of the project (installed as ``lerobot_imagine.policies``).

Each type registers with LeRobot when its package is imported; ``import lerobot_imagine``
imports them all.  This package itself imports none of them, so that a policy type can
use the frozen-base interface (``lerobot_imagine.frozen_bases``), which in turn loads
``flow_base``, without an import cycle.
"""
