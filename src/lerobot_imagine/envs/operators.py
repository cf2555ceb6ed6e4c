"""Operators of mixed skill: how a person's demonstrations differ from the scripted expert's.

A person teleoperating the PIPER does not repeat one trajectory: they approach from
different heights and sides, move at different speeds, hesitate, aim a little off, press or
push to different depths, try again when it did not work, and do not always start with the
same arm.  An :class:`OperatorProfile` says, as ranges, how far one operator's
demonstrations deviate from the scripted expert in each of these ways; the task's plan
draws the deviations of each move from them (see each task's ``_plan``).  robomimic's
multi-human data sorts its operators into ``better``, ``okay`` and ``worse``; so does
:data:`OPERATORS`, beside ``scripted``, the expert itself (every deviation zero), which is
the default, so recordings made before profiles existed are recorded by it.

Every range is drawn uniformly.  The draws come from the operator's own generator, seeded
from the episode seed (:meth:`Operator.for_episode`), apart from the expert's noise
generator: an episode's operator is reproducible, and the ``scripted`` operator leaves the
expert's actions exactly what they were.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

#: The operator an expert acts as unless told otherwise: the scripted expert itself.
DEFAULT_OPERATOR = "scripted"
#: The number recorded for an episode no operator profile recorded (a person's, or another
#: teleoperator's).
NO_PROFILE = -1
#: Mixed into the episode seed for the operator's generator, so that its draws are not the
#: expert noise generator's (seeded with the episode seed alone).
OPERATOR_STREAM = 0x0BE7


@dataclass(frozen=True)
class OperatorProfile:
    """How far one operator's demonstrations deviate from the scripted expert's.

    Args:
        description: one line on who this operator is.
        approach_height_mm: (lo, hi) change of the height at which the tool stops above its
            target before the decisive move (a button's press, the part's grasp), drawn per
            move; negative comes in lower.
        approach_side_mm: (lo, hi) horizontal distance of that stop from straight above the
            target, in a random direction: the side the operator comes from.  The
            insertions also draw the push's stand-off in front of the port from it, off the
            port's axis along its face.
        aim_error_mm: (lo, hi) distance, in a random direction across the move, between
            where the decisive move goes and its target: a press off the button's centre,
            a push beside the port's axis.
        depth_mm: (lo, hi) change of how deep the press (commanded into the button) or the
            push (commanded into the port) goes, drawn per move; negative is shallower.
        duration_scale: (lo, hi) factor on the length of every move, drawn per episode
            (above 1: slower).
        pause_probability: chance of a hesitation before each move.
        pause_steps: (lo, hi) length of a hesitation, in control steps.
        correction_probability: chance that, after a press that did not latch or a push
            that did not go in, the operator tries again once, as the scripted expert would
            (on target, at its depth).
        swap_order_probability: chance the arms go in the other order (the right button
            first; the right arm takes the part before the left one holds the receptacle).
    """

    description: str
    approach_height_mm: tuple[float, float] = (0.0, 0.0)
    approach_side_mm: tuple[float, float] = (0.0, 0.0)
    aim_error_mm: tuple[float, float] = (0.0, 0.0)
    depth_mm: tuple[float, float] = (0.0, 0.0)
    duration_scale: tuple[float, float] = (1.0, 1.0)
    pause_probability: float = 0.0
    pause_steps: tuple[int, int] = (0, 0)
    correction_probability: float = 0.0
    swap_order_probability: float = 0.0

    def __post_init__(self):
        for field in fields(self):
            value = getattr(self, field.name)
            if field.name.endswith(("_mm", "_scale", "_steps")) and not (len(value) == 2 and value[0] <= value[1]):
                raise ValueError(f"An operator's {field.name} is a range (lo, hi) with lo <= hi, got {value}.")
            if field.name.endswith("_probability") and not 0.0 <= value <= 1.0:
                raise ValueError(f"An operator's {field.name} is a probability in [0, 1], got {value}.")
        if self.duration_scale[0] <= 0 or self.pause_steps[0] < 0 or min(self.approach_side_mm + self.aim_error_mm) < 0:
            raise ValueError("An operator's duration_scale must be > 0, and its pause_steps, approach_side_mm and "
                             "aim_error_mm >= 0.")


#: The operator profiles by name.  A profile's position is its number in recorded datasets
#: (``episode.operator``): add new ones at the end, never reorder or remove one.
OPERATORS: dict[str, OperatorProfile] = {
    DEFAULT_OPERATOR: OperatorProfile("The scripted expert itself: the same path, speed and depth every time."),
    "better": OperatorProfile(
        "Careful and practised: near the expert's path, on target, rarely hesitates, retries a failed move.",
        approach_height_mm=(-10.0, 15.0), approach_side_mm=(0.0, 15.0), aim_error_mm=(0.0, 1.0),
        depth_mm=(0.0, 1.0), duration_scale=(0.85, 1.1), pause_probability=0.05, pause_steps=(3, 10),
        correction_probability=0.9, swap_order_probability=0.1,
    ),
    "okay": OperatorProfile(
        "Competent: a wider path and speed, aims within about the clearance, sometimes presses or pushes short.",
        approach_height_mm=(-15.0, 30.0), approach_side_mm=(0.0, 30.0), aim_error_mm=(0.0, 3.0),
        depth_mm=(-2.0, 1.0), duration_scale=(0.9, 1.2), pause_probability=0.15, pause_steps=(5, 20),
        correction_probability=0.6, swap_order_probability=0.3,
    ),
    "worse": OperatorProfile(
        "A novice: comes from anywhere, hesitates, aims past the clearance, often presses or pushes too shallow.",
        approach_height_mm=(-20.0, 45.0), approach_side_mm=(0.0, 45.0), aim_error_mm=(0.0, 4.5),
        depth_mm=(-3.0, 1.0), duration_scale=(0.9, 1.3), pause_probability=0.25, pause_steps=(5, 30),
        correction_probability=0.3, swap_order_probability=0.5,
    ),
}


def check_operator(name: str, what: str = "operator") -> OperatorProfile:
    """The profile called ``name``; an unknown name is refused, naming the profiles there are."""
    if name not in OPERATORS:
        raise ValueError(f"Unknown {what} {name!r}; the operator profiles are {list(OPERATORS)}.")
    return OPERATORS[name]


def operator_number(name: str) -> int:
    """``name``'s number in recorded datasets (its position in :data:`OPERATORS`)."""
    check_operator(name)
    return list(OPERATORS).index(name)


def operator_name(number: int) -> str | None:
    """The profile recorded as ``number`` (see :func:`operator_number`); None for :data:`NO_PROFILE`."""
    names = list(OPERATORS)
    if number == NO_PROFILE:
        return None
    if not 0 <= number < len(names):
        raise ValueError(f"No operator profile has number {number}; they are 0 to {len(names) - 1} ({names}), or "
                         f"{NO_PROFILE} for none.")
    return names[number]


class Operator:
    """One episode's operator: a profile and the generator its deviations are drawn from.

    A plan asks it for each deviation as it builds a move; every answer is in metres (or
    steps) and is exactly zero (or the expert's own value) for the ``scripted`` profile.
    """

    def __init__(self, name: str, rng: np.random.Generator):
        self.name = name
        self.profile = check_operator(name)
        self.rng = rng
        #: Drawn once per episode, so the operator moves at one pace throughout.
        self.duration_scale = float(self.rng.uniform(*self.profile.duration_scale))

    @classmethod
    def for_episode(cls, name: str, seed: int | None) -> Operator:
        """Operator ``name`` for the episode of ``seed`` (``None``: unseeded)."""
        entropy = None if seed is None else [OPERATOR_STREAM, int(seed)]
        return cls(name, np.random.default_rng(entropy))

    def _mm(self, span: tuple[float, float]) -> float:
        return float(self.rng.uniform(*span)) / 1000.0

    def _horizontal(self, span: tuple[float, float]) -> np.ndarray:
        radius, angle = self._mm(span), self.rng.uniform(0.0, 2.0 * np.pi)
        return radius * np.array([np.cos(angle), np.sin(angle), 0.0])

    def approach_height(self) -> float:
        """Change (m) of the height of the stop above the next decisive move's target."""
        return self._mm(self.profile.approach_height_mm)

    def approach_side(self, across: np.ndarray | None = None) -> np.ndarray:
        """Offset (m, a 3-vector) of that stop: horizontal in a random direction, or along
        ``across`` (a unit vector) one way or the other."""
        if across is None:
            return self._horizontal(self.profile.approach_side_mm)
        return self._mm(self.profile.approach_side_mm) * (1.0 if self.rng.random() < 0.5 else -1.0) * across

    def aim_error(self, across: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Error (m, a 3-vector) of the decisive move, in the plane of the two unit vectors
        ``across`` (default: horizontal)."""
        if across is None:
            return self._horizontal(self.profile.aim_error_mm)
        radius, angle = self._mm(self.profile.aim_error_mm), self.rng.uniform(0.0, 2.0 * np.pi)
        return radius * (np.cos(angle) * across[0] + np.sin(angle) * across[1])

    def depth(self) -> float:
        """Change (m) of the next press's or push's depth."""
        return self._mm(self.profile.depth_mm)

    def corrects(self) -> bool:
        """Whether the operator tries a failed move again."""
        return bool(self.rng.random() < self.profile.correction_probability)

    def swaps_order(self) -> bool:
        """Whether the arms go in the other order this episode."""
        return bool(self.rng.random() < self.profile.swap_order_probability)

    def hesitation(self) -> int:
        """Control steps the operator holds still before its next move (0: none)."""
        profile = self.profile
        if profile.pause_probability == 0 or self.rng.random() >= profile.pause_probability:
            return 0
        return int(self.rng.integers(profile.pause_steps[0], profile.pause_steps[1] + 1))
