"""What the paper reports (``imagine-rl.tex``, Section Experiments), defined once, to be
shown beside the simulator's numbers.  All of it was measured on real PIPER arms.

The paper gives no per-task success rates (its success figure has no numbers in the
text), only averages: Imagine-RL's "average relative success rate rise" over π0, TA-VLA
and DSRL after 50 warm-up and 5 × 10 online episodes, and PressButton's rise after
10 × 10.  Whether those are percentage points or relative percentages the text does not
say; the tables print them as given, beside our differences in percentage points.
"""

from __future__ import annotations

#: Imagine-RL's average rise over each method, in % as printed by the paper.
SUCCESS_RISE_OVER = {"flow_base": 60.0, "ta_vla": 60.0, "dsrl": 23.6}
#: PressButton's rise after 100 online episodes (10 rounds of 10), in %.
PRESS_BUTTON_RISE_AFTER_100 = 46.0

#: Table "Cosine similarity of visual predictions" (H_f = 10 rollouts).
VISUAL_COSINE = {"SocketPlugIn": 0.955, "PressButton": 0.915, "USBPlugIn": 0.881, "PegInHole": 0.901}
#: Table "Torque prediction performance": MAE, MSE, RMSE per task.
TORQUE_ERRORS = {
    "SocketPlugIn": {"mae": 0.0483, "mse": 0.0059, "rmse": 0.0770},
    "PressButton": {"mae": 0.0455, "mse": 0.0070, "rmse": 0.0834},
    "USBPlugIn": {"mae": 0.0449, "mse": 0.0053, "rmse": 0.0731},
    "PegInHole": {"mae": 0.0378, "mse": 0.0035, "rmse": 0.0589},
}
#: Fig. "Critic discrimination analysis": ΔQ of DSRL and of Imagine-RL per task.
DELTA_Q = {
    "SocketPlugIn": {"dsrl": 0.996, "imagine_rl": 1.367},
    "PressButton": {"dsrl": 0.474, "imagine_rl": 0.512},
    "USBPlugIn": {"dsrl": 0.876, "imagine_rl": 1.279},
    "PegInHole": {"dsrl": 1.552, "imagine_rl": 1.754},
}
