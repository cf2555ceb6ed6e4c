"""The command layer: one module per ``lerobot-imagine`` subcommand (``lerobot_imagine.cli``
maps each name to its ``main``), and :mod:`~lerobot_imagine.commands.lerobot_commands`, which
runs LeRobot's own console scripts for them.

A command module parses its options, runs the library and turns its errors into messages
and exit codes; where a command is nothing but orchestration (``pipeline``, ``train-base``,
``train``: the online loop, which runs ``lerobot-train`` and ``lerobot-eval`` each round) the
whole of it is here.  Commands may import each other and the library; no library module
imports a command (``tests/test_import_layers.py``).
"""
