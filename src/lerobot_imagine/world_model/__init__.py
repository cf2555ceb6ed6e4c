"""The frozen VTLWM judged as a world model: the paper's open-loop analysis on held-out
episodes against honest baselines (:mod:`.evaluation`), and the small pixel decoder that
shows what a predicted latent looks like (:mod:`.pixel_decoder`).  The model itself is the
policy type ``vtlwm`` (:mod:`lerobot_imagine.policies.vtlwm`)."""
