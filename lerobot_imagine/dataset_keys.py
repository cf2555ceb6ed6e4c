"""Dataset and batch keys the project adds to LeRobot's own (``lerobot.utils.constants``:
``observation.state``, ``observation.images.<camera>``, ``action``), defined once.

The recorder and the replay buffer write them, the sim env maps its observations onto
them, and the world model and the policies read them.  This module imports nothing, so
every layer can import it.
"""

#: The 14 actuator efforts (N·m for the hinges, N for the grippers), in their own column
#: beside ``observation.state``.
OBS_TORQUE = "observation.torque"
