"""Phase records: a phase is run once, and its wall time is the sum over every call that
worked on it, a failed or stopped one included."""

import json
import time

import pytest

from lerobot_imagine.experiments.phase_records import PhaseRecords


def test_a_phase_that_failed_once_records_the_time_of_both_calls_and_runs_no_more(tmp_path):
    records = PhaseRecords(tmp_path)

    def fails():
        time.sleep(1.2)
        raise RuntimeError("stopped")

    with pytest.raises(RuntimeError, match="stopped"):
        records.run("PressButton/rl/dsrl/seed0", {"steps": 5}, fails)
    assert records.get("PressButton/rl/dsrl/seed0") is None
    so_far = json.loads(records.unfinished_path("PressButton/rl/dsrl/seed0").read_text())
    assert so_far["calls"] == 1 and so_far["wall_min"] == pytest.approx(0.02, abs=0.006)

    def succeeds():
        time.sleep(1.2)
        return {"successes": 3, "episodes": 5}

    record, ran = records.run("PressButton/rl/dsrl/seed0", {"steps": 5}, succeeds)
    assert ran and record["calls"] == 2 and record["wall_min"] == pytest.approx(0.04, abs=0.011)
    assert record["results"] == {"successes": 3, "episodes": 5}
    assert not records.unfinished_path("PressButton/rl/dsrl/seed0").exists()
    assert records.all() == [record]
    again, ran = records.run("PressButton/rl/dsrl/seed0", {"steps": 5}, fails)
    assert not ran and again == record
    with pytest.raises(ValueError, match=r"steps: recorded 5, asked 6"):
        records.run("PressButton/rl/dsrl/seed0", {"steps": 6}, succeeds)
