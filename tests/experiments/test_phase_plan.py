"""Which phases a call runs: the chosen ones and the unfinished ones they need; a finished
phase whose outputs are gone is lost only when a phase still to run needs it, and then
every phase made from its outputs is stale and retired, records and folders moved aside."""

import json

from lerobot_imagine.experiments.phase_plan import Phase, plan, plan_table, retire
from lerobot_imagine.experiments.phase_records import PhaseRecords


def chain(out):
    """demos → base → (eval, rl → rl eval); each phase's work makes its folder."""
    def phase(name, needs=(), leaves=True):
        folder = out / name.replace("/", "_")
        model = folder / "model"

        def work():
            (model if leaves else folder).mkdir(parents=True)
            return {"done": name}

        return Phase(name, {"n": 1}, work, str, needs=needs, leaves=(model,) if leaves else (), writes=(folder,))

    return [phase("T/demos"), phase("T/base", ("T/demos",)), phase("T/eval/base", ("T/base",), leaves=False),
            phase("T/rl", ("T/base",)), phase("T/eval/rl", ("T/rl",), leaves=False)]


def run_all(phases, records):
    for phase in phases:
        records.run(phase.id, phase.settings, phase.work)


def test_a_chosen_phase_brings_the_unfinished_phases_it_needs_in_their_order(tmp_path):
    every, records = chain(tmp_path / "out"), PhaseRecords(tmp_path / "results")
    run_all(every[:1], records)
    todo = plan(every, [every[4]], records)
    assert [p.id for p in todo.phases] == ["T/base", "T/rl", "T/eval/rl"]
    assert todo.added == ["T/base", "T/rl"] and not todo.lost and not todo.stale


def test_outputs_gone_that_nothing_still_to_run_needs_leave_the_records_as_they_are(tmp_path):
    every, records = chain(tmp_path / "out"), PhaseRecords(tmp_path / "results")
    run_all(every, records)
    for phase in every:
        for folder in phase.writes:
            folder.rename(folder.with_name(folder.name + ".gone"))
    todo = plan(every, every, records)
    assert [p.id for p in todo.phases] == [p.id for p in every] and not todo.lost and not todo.stale


def test_a_lost_phase_makes_every_phase_made_from_it_stale_and_retiring_moves_them_aside(tmp_path):
    out, results = tmp_path / "out", tmp_path / "results"
    every, records = chain(out), PhaseRecords(results)
    run_all(every[:3], records)
    (out / "T_rl").mkdir()  # a killed run of T/rl, on the old base: no record
    (out / "T_base" / "model").rmdir()
    todo = plan(every, [every[4]], records)
    assert todo.lost == {"T/base": ([out / "T_base" / "model"], "T/rl")}
    assert todo.stale == ["T/base", "T/eval/base", "T/rl", "T/eval/rl"]
    before = {p.id: records.get(p.id) for p in every[:3]}
    aside = retire([p for p in every if p.id in todo.stale], records, results, out)
    assert [records.get(p.id) is None for p in every] == [False, True, True, True, True]
    assert json.loads((aside["results"] / "phases" / "T" / "eval" / "base.json").read_text()) == before["T/eval/base"]
    assert (aside["outputs"] / "T_rl").is_dir() and not (out / "T_rl").exists()
    assert (aside["outputs"] / "T_eval_base").is_dir() and (out / "T_demos" / "model").is_dir()
    again = plan(every, [every[4]], records)
    assert [p.id for p in again.phases] == ["T/base", "T/rl", "T/eval/rl"] and not again.lost


def test_the_plan_table_says_what_becomes_of_each_phase(tmp_path):
    out, results = tmp_path / "out", tmp_path / "results"
    every, records = chain(out), PhaseRecords(results)
    run_all(every[:3], records)
    (out / "T_base" / "model").rmdir()
    table = plan_table(plan(every, [every[4]], records), records).splitlines()
    assert table[2:5] == ["| 1 | T/base | lost: runs again with --redo_lost | ~0 |",
                          "| 2 | T/rl | to run (needed) | ? |", "| 3 | T/eval/rl | to run | ? |"]
    assert table[6] == "3 phase(s) to run, about 0.0 h from the finished phases of their kind, 2 of them of a kind not run yet."
    assert table[7].endswith("also retired, and left for a later call: T/eval/base.")


def test_the_finished_phases_whose_outputs_a_phase_to_run_reads_are_named(tmp_path):
    every, records = chain(tmp_path / "out"), PhaseRecords(tmp_path / "results")
    run_all(every[:2], records)
    todo = plan(every, [every[2], every[4]], records)
    assert [p.id for p in todo.phases] == ["T/eval/base", "T/rl", "T/eval/rl"] and todo.used == ["T/base"]
