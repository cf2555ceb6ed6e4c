"""Entry point for LeRobot's plugin discovery.

LeRobot imports every installed distribution whose name starts with ``lerobot_policy_``
(and the robot/env/teleoperator prefixes) by that exact module name.  This distribution
is called ``lerobot_policy_imagine``; importing it imports :mod:`lerobot_imagine`, which
registers every type the project adds (policies, the ``piper`` env, robots,
teleoperators).  Keep this module free of anything else.
"""

import lerobot_imagine  # noqa: F401
