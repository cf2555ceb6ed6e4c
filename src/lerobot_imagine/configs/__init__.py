"""The project's ready presets, installed as ``lerobot_imagine.configs``, and where a preset
path given to a command points, whatever the working directory."""

from __future__ import annotations

from pathlib import Path

#: ``configs/`` of the installed project: ``flow_base/``, ``imagine_rl/``, ``pipeline/``, ``vtlwm/``.
PRESETS = Path(__file__).parent


def find_preset(path: str | Path) -> Path:
    """``path`` itself when it names a file (absolute, or from the working directory), else
    the project's own preset of that name (``configs/vtlwm/cpu.json`` from anywhere)."""
    path = Path(path)
    if path.is_file():
        return path.resolve()
    packaged = PRESETS.joinpath(*path.parts[1:]) if path.parts[:1] == ("configs",) else None
    if packaged is not None and packaged.is_file():
        return packaged
    raise FileNotFoundError(f"No preset file {path}: not found from {Path.cwd()}, nor among the project's presets "
                            f"in {PRESETS} (expected a lerobot-train JSON config, such as configs/vtlwm/cpu.json).")
