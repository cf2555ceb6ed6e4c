"""N sim workers running the episodes of many seeds at once, in seed order, surviving a
killed worker.

The workers are the processes of a gymnasium ``AsyncVectorEnv`` with autoreset disabled
(:func:`make_worker_envs`): each runs one seed's episode at a time and, once it ends, the
next pending seed.  :func:`episodes_in_seed_order` drives them; what an episode is (the RL
loop's queries decoded by a base policy, the recorder's expert frames) is the caller's
``advance`` step.  Both the online loop (:func:`lerobot_imagine.rl.collect.collect_in_parallel`)
and the demonstration recorder (``lerobot-imagine record-demos --workers=N``) use it.

A worker that dies (killed, crashed) loses only its episode in flight: the vector env is
started again, the dead worker's seed is run again from its start, and each survivor goes
on with what ``carry_over`` keeps of its episode; a seed whose worker dies twice stops with
an error.  The workers ignore Ctrl-C and a closed terminal (SIGINT, SIGHUP, which a
terminal sends to the whole process group): the parent decides when they stop.
"""

from __future__ import annotations

import logging
import signal
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector.async_vector_env import AsyncState, _async_worker

logger = logging.getLogger(__name__)

#: What a sim worker that died (killed, crashed) looks like from AsyncVectorEnv's pipes.
WORKER_GONE = (EOFError, ConnectionError, BrokenPipeError)

#: How long a restart waits for the worker whose pipe broke to have exited.
DEATH_NOTICE_S = 5.0

#: Signals a terminal sends to every process of its group; the workers leave them to the parent.
TERMINAL_SIGNALS = (signal.SIGINT, signal.SIGHUP)


@dataclass
class WorkerSlot:
    """One sim worker's episode in flight: its seed (None: idle), what has been recorded of
    the episode, its latest observation, and what it re-executes after a restart."""

    seed: int | None = None
    episode: Any = None
    observation: dict | None = None
    replay: list = field(default_factory=list)


def worker_observation(observations, index: int):
    """Worker ``index``'s observation out of AsyncVectorEnv's batched (nested dict) ones."""
    if isinstance(observations, dict):
        return {key: worker_observation(value, index) for key, value in observations.items()}
    return observations[index]


def make_worker_envs(make_env: Callable[[], gym.Env], workers: int) -> gym.vector.AsyncVectorEnv:
    """``workers`` copies of ``make_env()`` (picklable: a module-level function or a
    ``partial`` of one), each in its own spawned process, autoreset disabled."""
    if workers < 1:
        raise ValueError(f"The number of sim workers must be at least 1, got {workers}.")
    # The workers start with the terminal signals blocked (a Ctrl-C while one imports would kill
    # it); in the parent they are only held back until the workers run.
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, TERMINAL_SIGNALS)
    try:
        return gym.vector.AsyncVectorEnv([make_env] * workers, context="spawn",
                                         worker=_worker_ignoring_terminal_signals,
                                         autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _worker_ignoring_terminal_signals(*args) -> None:
    """gymnasium's worker process loop, with :data:`TERMINAL_SIGNALS` ignored (set here, in
    the worker process: AsyncVectorEnv also calls ``make_env`` in the parent, for the spaces)."""
    for sig in TERMINAL_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, TERMINAL_SIGNALS)
    _async_worker(*args)


def episodes_in_seed_order(make_envs: Callable[[], gym.vector.VectorEnv], seeds: Iterable[int],
                           new_episode: Callable[[], Any],
                           advance: Callable[[gym.vector.VectorEnv, list[WorkerSlot]], list[int]],
                           carry_over: Callable[[WorkerSlot], WorkerSlot],
                           stop: Callable[[], bool] = lambda: False) -> Iterator[tuple[int, Any]]:
    """``(seed, episode)`` for each of ``seeds``, in that order, from the workers of
    ``make_envs()``.

    ``new_episode()`` is what a worker's slot holds when its seed starts;
    ``advance(envs, slots)`` steps the workers (idle slots have no seed) and returns the
    indices of the slots whose episode ended; ``carry_over(slot)`` is the slot a surviving
    worker starts again with after a restart (its seed kept).  A pair is yielded once every
    earlier seed's has been, so a consumer that writes them as they come writes them in
    seed order.  ``stop()`` is asked before every ``advance``: true ends the iteration, the
    episodes in flight dropped."""
    order = list(seeds)
    pending = deque(order)
    envs = make_envs()
    try:
        slots = [WorkerSlot() for _ in range(envs.num_envs)]
        done: dict[int, Any] = {}
        deaths: Counter[int] = Counter()
        _start(envs, slots, pending, range(len(slots)), new_episode)
        emitted = 0
        while any(slot.seed is not None for slot in slots) and not stop():
            try:
                ended = advance(envs, slots)
                for i in ended:
                    done[slots[i].seed] = slots[i].episode
                    slots[i] = WorkerSlot()
                _start(envs, slots, pending, ended, new_episode)
            except WORKER_GONE:
                envs = _restart(envs, make_envs, slots, pending, deaths, new_episode, carry_over)
                continue
            while emitted < len(order) and order[emitted] in done:
                yield order[emitted], done.pop(order[emitted])
                emitted += 1
    finally:
        envs.close(terminate=True)


def _start(envs, slots: list[WorkerSlot], pending: deque, indices, new_episode: Callable[[], Any]) -> None:
    """Reset the idle workers among ``indices`` with the next pending seeds, and the ones that
    already hold a seed (after a restart) with theirs."""
    for i in indices:
        if slots[i].seed is None and pending:
            slots[i] = WorkerSlot(seed=pending.popleft(), episode=new_episode())
    mask = np.array([i in indices and slot.seed is not None for i, slot in enumerate(slots)])
    if not mask.any():
        return
    observations, _ = envs.reset(seed=[slot.seed for slot in slots], options={"reset_mask": mask})
    for i in np.flatnonzero(mask):
        slots[i].observation = worker_observation(observations, i)


def _restart(envs, make_envs, slots: list[WorkerSlot], pending: deque, deaths: Counter,
             new_episode: Callable[[], Any], carry_over: Callable[[WorkerSlot], WorkerSlot]):
    """Start the workers again after one died: the dead one's seed goes first in line, the
    others carry over what they recorded.  A seed whose worker dies twice is not run again."""
    # A killed process's pipe breaks as it exits, a moment before it counts as not alive: its
    # sentinel (closed in that same moment) says which one it was.
    ended = set(wait([process.sentinel for process in envs.processes], timeout=DEATH_NOTICE_S))
    dead = [i for i, process in enumerate(envs.processes) if process.sentinel in ended]
    envs._state = AsyncState.DEFAULT  # the call that failed will never complete: close without waiting for it
    envs.close(terminate=True)
    for i, slot in enumerate(slots):
        if slot.seed is None:
            continue
        if i in dead:
            deaths[slot.seed] += 1
            if deaths[slot.seed] > 1:
                raise RuntimeError(f"The sim worker running seed {slot.seed} died twice (killed, or the simulator "
                                   f"crashes on that episode); the episodes before it are kept.")
            logger.warning("The sim worker running seed %d died; its episode is run again.", slot.seed)
            pending.appendleft(slot.seed)
            slots[i] = WorkerSlot()
        else:
            slots[i] = carry_over(slot)
    envs = make_envs()
    _start(envs, slots, pending, range(len(slots)), new_episode)
    return envs
