"""Command-line options parsed by draccus, a rejected value reported in one line."""

from __future__ import annotations

import sys

import draccus
from draccus.utils import ParsingError


def parse_or_exit(config_class):
    """``draccus.parse(config_class)``; an option a config refuses (its ``ValueError``, which
    names the value and what was expected) ends the program with that message and exit code 2."""
    try:
        return draccus.parse(config_class=config_class)
    except ParsingError as exc:
        cause = exc.__cause__
        while isinstance(cause, ParsingError) and cause.__cause__ is not None:
            cause = cause.__cause__
        if not isinstance(cause, ValueError):
            raise
        print(f"{sys.argv[0]}: {cause}", file=sys.stderr)
        raise SystemExit(2) from None
