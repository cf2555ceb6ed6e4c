"""The ``lerobot-imagine`` subcommands that are only a command line over the library: each
module's ``main`` parses its options, runs the library and turns its errors into messages
and exit codes (see ``lerobot_imagine.cli``)."""
