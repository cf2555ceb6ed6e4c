"""``lerobot-imagine``: the project's own commands (LeRobot's scripts do the rest)."""

from __future__ import annotations

import sys

COMMANDS = {
    "pipeline": "lerobot_imagine.commands.pipeline:main",
    "reproduce": "lerobot_imagine.commands.reproduce:main",
    "demo": "lerobot_imagine.commands.demo:main",
    "record": "lerobot_imagine.commands.record:main",
    "record-demos": "lerobot_imagine.commands.record_demos:main",
    "train-base": "lerobot_imagine.commands.train_base:main",
    "prepare-buffer": "lerobot_imagine.commands.prepare_buffer:main",
    "train": "lerobot_imagine.commands.train:main",
    "critic-discrimination": "lerobot_imagine.commands.critic_discrimination:main",
    "steerability": "lerobot_imagine.commands.steerability:main",
    "operator-success": "lerobot_imagine.commands.operator_success:main",
    "branch-test": "lerobot_imagine.commands.branching:main",
    "eval-world-model": "lerobot_imagine.commands.eval_world_model:main",
    "serve": "lerobot_imagine.commands.serve:main",
    "robot-client": "lerobot_imagine.commands.robot_client:main",
}


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print("usage: lerobot-imagine <command> [--help] [options]\n\ncommands:")
        for name, target in COMMANDS.items():
            print(f"  {name:22s} {target}")
        sys.exit(0 if argv and argv[0] in ("-h", "--help") else 2)
    module_name, func = COMMANDS[argv[0]].split(":")
    import importlib

    sys.argv = [f"lerobot-imagine {argv[0]}", *map(located_config_path, argv[1:])]
    getattr(importlib.import_module(module_name), func)()


def located_config_path(arg: str) -> str:
    """``--config_path=configs/<policy>/<name>.json`` naming one of the project's presets,
    made the installed preset's path when no such file is found from the working directory
    (any other argument unchanged), so a command takes its preset from anywhere."""
    if not arg.startswith("--config_path="):
        return arg
    from lerobot_imagine.configs import find_preset

    path = arg.split("=", 1)[1]
    try:
        return f"--config_path={find_preset(path)}"
    except FileNotFoundError:
        return arg  # the command reports the missing file itself
