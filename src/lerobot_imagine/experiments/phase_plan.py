"""Which phases of a long experiment a call runs, and what becomes of finished phases whose
outputs are gone.

A phase names the phases whose outputs its work reads (``needs``), the paths it leaves for
them (``leaves``: a checkpoint, a replay buffer) and every folder its work writes
(``writes``).  Records are small and committed; outputs are large and live elsewhere, so a
checkout can hold the record of a phase whose outputs another machine (or a cleaned disk)
no longer has.  Such a phase is *lost* once a phase still to run needs it::

    demos ──► base ──► warm-up ──► VTLWM ──► Imagine-RL run ──► its evaluation
                 └──► its evaluation      (VTLWM's checkpoint deleted: VTLWM is lost)

Running a lost phase again makes new outputs, so every phase made from the old ones (the
Imagine-RL run and its evaluation above, finished or half-done) would mix two versions of
the experiment; those phases are *stale*.  :func:`plan` finds both, and :func:`retire`
moves the stale phases' records and folders under ``retired/<time>/`` (nothing is
deleted), after which they run again like phases that never ran.  Finished phases whose
outputs are gone but which nothing still to run needs keep their records: their results
stand.
"""

from __future__ import annotations

import datetime
import os
import re
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .phase_records import PhaseRecords

RETIRED = "retired"


@dataclass
class Phase:
    """One phase: its id, the settings that decide its outcome, its work (returning the
    results) and a one-line description of them, what it reads and what it writes."""

    id: str
    settings: dict
    work: Callable[[], dict]
    describe: Callable[[dict], str]
    needs: tuple[str, ...] = ()
    leaves: tuple[Path, ...] = ()
    writes: tuple[Path, ...] = ()


@dataclass
class Plan:
    """What a call does, in the order the phases are listed.

    Fields:
        phases: the chosen phases and the unfinished (or lost) phases they need.
        added: ids of the phases in ``phases`` that were not chosen, but are needed.
        used: ids of the finished phases, not in ``phases``, whose outputs a phase to run reads.
        lost: each lost phase, with the outputs that are gone and a phase that needs it.
        stale: ids of the lost phases and of every phase made from their outputs.
    """

    phases: list[Phase]
    added: list[str] = field(default_factory=list)
    used: list[str] = field(default_factory=list)
    lost: dict[str, tuple[list[Path], str]] = field(default_factory=dict)
    stale: list[str] = field(default_factory=list)


def plan(every: list[Phase], chosen: list[Phase], records: PhaseRecords) -> Plan:
    """The phases to go through for ``chosen`` (a selection of ``every``, which lists all
    the experiment's phases in the order they run)."""
    by_id = {phase.id: phase for phase in every}
    if unknown := sorted({need for phase in every for need in phase.needs} - set(by_id)):
        raise ValueError(f"Phases need {unknown}, which are not among the experiment's phases.")
    finished = {phase.id for phase in every if records.get(phase.id) is not None}
    gone = {phase.id: missing for phase in every if phase.id in finished
            and (missing := [path for path in phase.leaves if not path.exists()])}
    wanted: dict[str, None] = {}
    used: dict[str, None] = {}
    lost: dict[str, tuple[list[Path], str]] = {}

    def want(phase_id: str) -> None:
        if phase_id in wanted:
            return
        wanted[phase_id] = None
        for need in by_id[phase_id].needs:
            if need in gone:
                lost.setdefault(need, (gone[need], phase_id))
            if need not in finished or need in gone:
                want(need)
            else:
                used[need] = None

    for phase in chosen:
        if phase.id not in finished:
            want(phase.id)
    users: dict[str, list[str]] = defaultdict(list)
    for phase in every:
        for need in phase.needs:
            users[need].append(phase.id)
    stale: set[str] = set()
    stack = list(lost)
    while stack:
        if (phase_id := stack.pop()) not in stale:
            stale.add(phase_id)
            stack.extend(users[phase_id])
    chosen_ids = {phase.id for phase in chosen}
    return Plan(phases=[phase for phase in every if phase.id in chosen_ids or phase.id in wanted],
                added=[phase.id for phase in every if phase.id in wanted and phase.id not in chosen_ids],
                used=[phase.id for phase in every if phase.id in used and phase.id not in chosen_ids],
                lost=lost, stale=[phase.id for phase in every if phase.id in stale])


def retire(phases: list[Phase], records: PhaseRecords, results_dir: Path, output_dir: Path) -> dict[str, Path]:
    """Move the records (and time files) of ``phases`` and what they wrote under
    ``<results_dir>/retired/<UTC time>/`` and ``<output_dir>/retired/<UTC time>/``, keeping
    their relative paths; those folders."""
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
    roots = {"results": Path(results_dir).resolve(), "outputs": Path(output_dir).resolve()}
    aside = {name: root / RETIRED / stamp for name, root in roots.items()}
    for phase in phases:
        moves = [path for path in (records.path(phase.id), records.unfinished_path(phase.id)) if path.exists()]
        moves += [path for path in phase.writes if path.exists()]
        for path in moves:
            path = path.resolve()
            name = next((n for n, root in roots.items() if path.is_relative_to(root)), None)
            if name is None:
                raise ValueError(f"{path}, written by the phase {phase.id}, is neither under {roots['results']} "
                                 f"nor under {roots['outputs']}; it cannot be retired.")
            target = aside[name] / path.relative_to(roots[name])
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)
    return aside


def kind(phase_id: str) -> str:
    """What a phase does whatever its task, seed and round: ``PressButton/rl/dsrl/seed2``
    is ``rl/dsrl/seed*``."""
    return re.sub(r"(seed|round)\d+", r"\1*", phase_id.partition("/")[2])


def plan_table(todo: Plan, records: PhaseRecords) -> str:
    """The plan as Markdown: every phase it goes through, what becomes of it, and how long
    the finished phases of its kind took on average (of every task)."""
    finished = records.all()
    took: dict[str, list[float]] = defaultdict(list)
    for record in finished:
        took[kind(record["phase"])].append(record["wall_min"])
    rows, to_run, estimate, unknown = [], 0, 0.0, 0
    for number, phase in enumerate(todo.phases, start=1):
        record = records.get(phase.id)
        if phase.id in todo.lost:
            state = "lost: runs again with --redo_lost"
        elif record is not None and phase.id in todo.stale:
            state = "made from a lost phase: retired and run again with --redo_lost"
        elif record is not None:
            rows.append(f"| {number} | {phase.id} | finished | {record['wall_min']:.1f} |")
            continue
        else:
            state = "to run" + (" (needed)" if phase.id in todo.added else "")
            if phase.id in todo.stale and any(path.exists() for path in phase.writes):
                state += "; what it left, made from a lost phase, is set aside with --redo_lost"
        times = took.get(kind(phase.id))
        to_run += 1
        if times:
            estimate += sum(times) / len(times)
        else:
            unknown += 1
        rows.append(f"| {number} | {phase.id} | {state} | {f'~{sum(times) / len(times):.0f}' if times else '?'} |")
    retired = [phase for phase in todo.stale
               if phase not in {p.id for p in todo.phases} and records.get(phase) is not None]
    lines = ["| # | phase | state | wall time (min) |", "|---|---|---|---|", *rows, "",
             f"{to_run} phase(s) to run, about {estimate / 60:.1f} h from the finished phases of their kind"
             + (f", {unknown} of them of a kind not run yet" if unknown else "") + "."]
    if retired:
        lines.append(f"With --redo_lost, these finished phases made from a lost one are also retired, and left for "
                     f"a later call: {', '.join(retired)}.")
    return "\n".join(lines)
