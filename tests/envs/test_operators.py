"""Operator profiles: the scripted one is the expert as it was, action for action; the others
move where their declared ranges say (approach height and side, aim, press depth, order of
the arms, pace), reproducibly from the episode seed; and a worse operator's failures are a
person's (a press too shallow to latch, a push that stops short), not the simulator's."""

import hashlib

import numpy as np
import pytest

from lerobot_imagine.envs import OPERATORS, PiperEnv, check_operator
from lerobot_imagine.envs.experts import TIP_BELOW_TCP
from lerobot_imagine.envs.operators import Operator, OperatorProfile, operator_name, operator_number
from lerobot_imagine.envs.tasks.press_button import APPROACH_CLEARANCE, BUTTON_PROTRUSION, LATCH_DEPTH, PRESS_DEPTH

#: The first 16 hex digits of sha256 over the float32 actions of the expert's whole episode,
#: as the expert computed them before operator profiles existed (task, seed, noise, options).
EXPERT_BEFORE_PROFILES = [
    ("PressButton", 3, 0.5, {}, 165, "300cb546fc90587a"),
    ("PressButton", 2, 0.0, {"press_depth_mm": (4.0, 14.0)}, 300, "fb007719f247a96c"),
    ("USBPlugIn", 2, 0.3, {}, 206, "3110ca227d3187cc"),
]


def run_episode(env, seed, operator=None, expert_noise=0.0, **options):
    """The actions, last info and episode maximum of each progress number of one expert
    episode (``operator`` None: the expert's default)."""
    _, info = env.reset(seed=seed)
    if operator is not None:
        options["operator"] = operator
    expert = env.make_expert(expert_noise=expert_noise, seed=seed, **options)
    actions, peak = [], dict(info["progress"])
    for _ in range(env.task.max_episode_steps):
        actions.append(expert())
        _, _, terminated, _, info = env.step(actions[-1])
        peak = {name: max(peak[name], value) for name, value in info["progress"].items()}
        if terminated:
            break
    return np.array(actions), info, peak


@pytest.mark.parametrize("task, seed, noise, options, steps, digest", EXPERT_BEFORE_PROFILES)
def test_the_default_operator_is_the_expert_as_it_was(task, seed, noise, options, steps, digest):
    actions, _, _ = run_episode(PiperEnv(task, cameras=()), seed, None, noise, **options)
    assert len(actions) == steps
    assert hashlib.sha256(actions.tobytes()).hexdigest()[:16] == digest


def test_the_scripted_operator_is_the_default():
    env = PiperEnv("PressButton", cameras=())
    np.testing.assert_array_equal(run_episode(env, 3, "scripted", 0.5)[0], run_episode(env, 3, None, 0.5)[0])


def press_plan(env, seed, operator):
    """The moves of one PressButton episode as ``operator`` plans them, read off its segments
    (each arm's goal, the holds, the steps) without running the simulation: the plan reads
    the simulation only to see whether a press latched, and none has here, so every
    correction the operator makes is in it too."""
    env.reset(seed=seed)
    expert = env.make_expert(seed=seed, operator=operator)
    cap_top = {side: env.data.xpos[env.task.button_body[side]][2] + BUTTON_PROTRUSION for side in ("left", "right")}
    cap_xy = {side: env.data.xpos[env.task.button_body[side]][:2].copy() for side in ("left", "right")}
    segments = list(expert.plan)
    moves = [(side, getattr(s, side)) for s in segments for side in ("left", "right") if getattr(s, side) is not None]
    return segments, moves, cap_top, cap_xy


@pytest.mark.parametrize("operator", ["better", "okay", "worse"])
def test_a_profile_approaches_aims_and_presses_within_its_declared_ranges(operator):
    profile, env = OPERATORS[operator], PiperEnv("PressButton", cameras=())
    heights, sides, aims, depths, first_arms = [], [], [], [], []
    for seed in range(40):
        _, moves, cap_top, cap_xy = press_plan(env, seed, operator)
        first_arms.append(moves[0][0])
        for side in ("left", "right"):
            goals = [goal for arm, goal in moves if arm == side]
            approach, press = goals[0], goals[1]  # each arm's plan opens: approach, press
            above_cap = approach.pos[2] - cap_top[side] - TIP_BELOW_TCP
            heights.append(1000 * (above_cap - APPROACH_CLEARANCE))
            sides.append(1000 * np.linalg.norm(approach.pos[:2] - cap_xy[side]))
            aims.append(1000 * np.linalg.norm(press.pos[:2] - cap_xy[side]))
            depths.append(1000 * (cap_top[side] + TIP_BELOW_TCP - press.pos[2] - PRESS_DEPTH))
    for drawn, (lo, hi) in [(heights, profile.approach_height_mm), (sides, profile.approach_side_mm),
                            (aims, profile.aim_error_mm), (depths, profile.depth_mm)]:
        assert lo - 1e-6 <= min(drawn) and max(drawn) <= hi + 1e-6, (drawn, lo, hi)
        assert max(drawn) - min(drawn) > 0.5 * (hi - lo)  # the draws spread over the range
    swapped = first_arms.count("right") / len(first_arms)
    assert (swapped > 0) == (profile.swap_order_probability > 0)
    assert abs(swapped - profile.swap_order_probability) < 0.2


def test_the_scripted_plan_has_no_deviation_and_the_same_seed_draws_the_same_operator():
    env = PiperEnv("PressButton", cameras=())
    segments, moves, cap_top, cap_xy = press_plan(env, 5, "scripted")
    assert [s.steps for s in segments] == [35, 30, 8, 20, 35, 30, 8, 20, 30]
    assert [side for side, _ in moves][:2] == ["left", "left"]
    press = moves[1][1]
    np.testing.assert_allclose(press.pos[:2], cap_xy["left"], atol=1e-12)
    assert cap_top["left"] + TIP_BELOW_TCP - press.pos[2] == pytest.approx(PRESS_DEPTH, abs=1e-12)
    first, again, other = (plan_table(press_plan(env, seed, "worse")[0]) for seed in (5, 5, 6))
    np.testing.assert_array_equal(first, again)
    assert first.shape != other.shape or not np.array_equal(first, other, equal_nan=True)


def plan_table(segments) -> np.ndarray:
    """One row per segment: its steps, then each arm's goal position (NaN: holds)."""
    def goal(target):
        return np.full(3, np.nan) if target is None else target.pos
    return np.array([[s.steps, *goal(s.left), *goal(s.right)] for s in segments])


def test_a_worse_operator_moves_at_its_own_pace_and_hesitates():
    profile, env = OPERATORS["worse"], PiperEnv("PressButton", cameras=())
    for seed in range(8):
        env.reset(seed=seed)
        expert = env.make_expert(seed=seed, operator="worse")
        scale = expert.operator.duration_scale
        assert profile.duration_scale[0] <= scale <= profile.duration_scale[1]
        moves = [s.steps for s in expert.plan if s.left is not None or s.right is not None]
        assert moves[:2] == [round(35 * scale), round(30 * scale)]  # the approach and the press, at its pace
    operator = Operator.for_episode("worse", 0)
    pauses = [operator.hesitation() for _ in range(2000)]
    taken = [p for p in pauses if p]
    assert abs(len(taken) / len(pauses) - profile.pause_probability) < 0.03
    assert profile.pause_steps[0] <= min(taken) and max(taken) <= profile.pause_steps[1]
    assert not any(Operator.for_episode("scripted", 0).hesitation() for _ in range(100))


#: PressButton seeds the worse operator fails (2) and succeeds (3) on.
WORSE_PRESS_SEEDS = (2, 3)


def test_worse_presses_fail_by_stopping_short_of_the_latch():
    """Every failed PressButton episode of the worse operator left a button above the latch
    depth without damage or a shoved console, and the same seeds succeed for the expert."""
    env = PiperEnv("PressButton", cameras=())
    failures = 0
    for seed in WORSE_PRESS_SEEDS:
        _, info, peak = run_episode(env, seed, "worse")
        assert not info["is_severe_failure"], (seed, info)
        if not info["is_success"]:
            failures += 1
            assert min(peak["left_button_mm"], peak["right_button_mm"]) < 1000 * LATCH_DEPTH, (seed, peak)
        assert run_episode(env, seed, "scripted")[1]["is_success"], seed
    assert failures == 1


def test_a_worse_push_stops_short_of_the_success_depth():
    """USBPlugIn seed 6: the worse operator's push goes in, but not the 11 mm success needs;
    the expert's succeeds."""
    env = PiperEnv("USBPlugIn", cameras=())
    _, info, peak = run_episode(env, 6, "worse")
    assert not info["is_success"] and not info["is_severe_failure"]
    assert 5.0 < peak["insertion_mm"] < 1000 * env.task.geometry.success_depth
    assert run_episode(env, 6, "scripted")[1]["is_success"]


def test_profiles_and_numbers_are_checked():
    assert [operator_name(operator_number(name)) for name in OPERATORS] == list(OPERATORS)
    assert operator_name(-1) is None
    with pytest.raises(ValueError, match=r"Unknown operator 'novice'; the operator profiles are \['scripted', "
                                         r"'better', 'okay', 'worse'\]"):
        check_operator("novice")
    with pytest.raises(ValueError, match=r"No operator profile has number 7"):
        operator_name(7)
    with pytest.raises(ValueError, match=r"depth_mm is a range \(lo, hi\) with lo <= hi, got \(2.0, 1.0\)"):
        OperatorProfile("backwards", depth_mm=(2.0, 1.0))
    with pytest.raises(ValueError, match=r"pause_probability is a probability in \[0, 1\], got 1.5"):
        OperatorProfile("always", pause_probability=1.5)
    with pytest.raises(ValueError, match=r"Unknown operator 'novice'"):
        PiperEnv("PegInHole", cameras=()).make_expert(seed=0, operator="novice")
