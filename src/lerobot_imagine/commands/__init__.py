"""The command layer: one module per ``lerobot-imagine`` subcommand (``lerobot_imagine.cli``
maps each name to its ``main``).

A command module parses its options, calls the library and turns its errors into messages
and exit codes; the work itself (the online loop, the reproduction, the pipeline, running
LeRobot's own console scripts) lives in the library below.  No library module imports a
command (``tests/test_import_layers.py``).
"""
