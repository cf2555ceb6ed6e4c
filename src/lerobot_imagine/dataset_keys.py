"""Dataset and batch keys the project adds to LeRobot's own (``lerobot.utils.constants``:
``observation.state``, ``observation.images.<camera>``, ``action``, and the outcome flags
``next.reward``, ``next.done``, ``next.truncated``, ``next.success``, re-exported here), defined once.

The recorder and the replay buffer write them, the sim env maps its observations onto
them, and the world model and the policies read them.  This module imports only LeRobot's
constants, so every layer can import it.  The names are the columns of recorded datasets
and replay buffers on disk: renaming one would make saved data unreadable.
"""

from lerobot.utils.constants import DONE, REWARD, SUCCESS, TRUNCATED  # noqa: F401  (LeRobot's, re-exported)

#: The 14 actuator efforts (N·m for the hinges, N for the grippers), in their own column
#: beside ``observation.state``.
OBS_TORQUE = "observation.torque"

#: What follows a control step (a frame) or a VLA query (a transition): its outcome flags
#: (LeRobot's ``next.reward``, ``next.done``, ``next.truncated``, ``next.success``, and
#: :data:`SEVERE_FAILURE`), and o_{t+1}'s world-model inputs (``next.wm.*``).
NEXT_PREFIX = "next."
#: The step or query ended the episode in a severe failure (the object knocked off, ...).
SEVERE_FAILURE = NEXT_PREFIX + "severe_failure"
#: γ^{n·H_q} of an n-step return, when a batch's rows sum n queries (the fast learner's table);
#: without it a batch's rows are one query each, discounted by the policy's γ^{H_q}.
DISCOUNT = NEXT_PREFIX + "discount"

#: The episode's outcome and seed, on every frame of it.
EPISODE_SUCCESS = "episode.success"
EPISODE_SEVERE_FAILURE = "episode.severe_failure"
EPISODE_SEED = "episode.seed"
#: The scripted operator profile that recorded the episode, by its number
#: (``lerobot_imagine.envs.operators.operator_number``; -1: none, a person or another teleoperator).
EPISODE_OPERATOR = "episode.operator"

#: o_{t+1} of a replay-buffer transition is stored under ``observation.next.*``
#: (``observation.next.images.top``, ``observation.next.state``): LeRobot's batch converter
#: keeps every ``observation.*`` key, in fresh and in reloaded processors alike.
NEXT_OBSERVATION_PREFIX = "observation.next."


def next_observation_key(key: str) -> str:
    """The buffer column of o_{t+1} for the o_t column ``key`` (``observation.state`` →
    ``observation.next.state``)."""
    if not key.startswith("observation."):
        raise ValueError(f"{key!r} is not an observation key.")
    return NEXT_OBSERVATION_PREFIX + key.removeprefix("observation.")


def current_observation_key(key: str) -> str:
    """The o_t column of the o_{t+1} column ``key`` (``observation.next.state`` →
    ``observation.state``)."""
    if not key.startswith(NEXT_OBSERVATION_PREFIX):
        raise ValueError(f"{key!r} is not an o_(t+1) key ({NEXT_OBSERVATION_PREFIX}*).")
    return "observation." + key.removeprefix(NEXT_OBSERVATION_PREFIX)


#: The noise actor's latent w of a transition (the parameterization maps it to the base's
#: noise ε).  The column is called ``noise`` on disk.
LATENT = "noise"

#: The world-model inputs of a transition (``lerobot-imagine prepare-buffer`` writes them;
#: ``next.wm.*`` are o_{t+1}'s): the encoded history X^hist, its validity and actions, the
#: previous window's rollout X^prev and its validity, and the executed chunk's rollout X^fut.
WM_PREFIX = "wm."
WM_HISTORY = WM_PREFIX + "history"
WM_HISTORY_VALID = WM_PREFIX + "history_valid"
WM_HISTORY_ACTIONS = WM_PREFIX + "history_actions"
WM_PREVIOUS = WM_PREFIX + "previous"
WM_PREVIOUS_VALID = WM_PREFIX + "previous_valid"
WM_EXECUTED_FUTURE = WM_PREFIX + "executed_future"
#: What the world model remembers of an episode at a query, in ``WorldModelHistory``'s order.
WM_MEMORY = (WM_HISTORY, WM_HISTORY_VALID, WM_HISTORY_ACTIONS, WM_PREVIOUS, WM_PREVIOUS_VALID)
