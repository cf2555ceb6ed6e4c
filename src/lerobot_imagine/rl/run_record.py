"""What an online run was started with, kept in ``<output_dir>/run.json``: its task, its
frozen base (the path given and a fingerprint of its weights) and its method.  A resume
must ask for the same, so two tasks or two bases never share one replay buffer."""

from __future__ import annotations

import json
import os
from pathlib import Path

FILE_NAME = "run.json"


def check_or_record_run(out: Path, task: str, base_policy_path: str, base_fingerprint: str,
                        use_world_model: bool) -> None:
    """Record a new run, or check that a resumed one was started with this task, base and
    method (the base may have moved: its weights decide); raise naming both values."""
    wanted = {"task": task, "base_policy_path": base_policy_path, "base_fingerprint": base_fingerprint,
              "use_world_model": use_world_model}
    path = out / FILE_NAME
    if path.is_file():
        recorded = json.loads(path.read_text())
        differences = []
        if recorded["task"] != task:
            differences.append(f"its task is {recorded['task']}, not --task={task}")
        if recorded["base_fingerprint"] != base_fingerprint:
            differences.append(f"its base is {recorded['base_policy_path']}, not --base_policy_path="
                               f"{base_policy_path} (the weights differ)")
        if recorded["use_world_model"] != use_world_model:
            differences.append(f"it was started with --use_world_model={str(recorded['use_world_model']).lower()}, "
                               f"not --use_world_model={str(use_world_model).lower()}")
        if differences:
            raise ValueError(f"Cannot resume the run in {out}: " + "; ".join(differences) + ". Resume it with its "
                             "own settings, or start another run with another --output_dir.")
        if recorded == wanted:
            return
    out.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f"{FILE_NAME}.partial")
    partial.write_text(json.dumps(wanted, indent=2) + "\n")
    os.replace(partial, path)
