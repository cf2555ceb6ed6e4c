"""Measurements of a frozen base and of critics, made before (or beside) RL: how far the
base's noise moves its chunks and outcomes (:mod:`.steerability`), what one decisive query's
noise decides (:mod:`.branching`, the branch test), and whether a critic ranks candidate
chunks by their real outcomes (:mod:`.critic_discrimination`)."""
