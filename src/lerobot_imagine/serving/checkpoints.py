"""The checkpoints a policy server may load: an allow-list fixed when it starts.

``lerobot-imagine serve --policy_path=P`` serves P alone; ``--policy_paths=[P1,P2]`` adds others.
Each is resolved once, at start (a ``lerobot-train`` run folder to its last ``pretrained_model``,
as :func:`~lerobot_imagine.frozen_bases.loading.resolve_pretrained_path` does), and a server
whose checkpoints do not all exist and have a served policy type does not start.

A client's ``pretrained_name_or_path`` selects an entry when it is, as given or as a real path
(symbolic links and ``..`` resolved on the server), the path the entry was named by or the folder
it resolved to.  Nothing else is loaded, so no client makes the server read a folder or fetch a
hub model it was not started with.
"""

import os
from dataclasses import dataclass

from lerobot_imagine.frozen_bases.loading import pretrained_policy_type, resolve_pretrained_path


class CheckpointNotServed(Exception):
    """A client asked for a checkpoint outside the allow-list."""


@dataclass(frozen=True)
class ServedCheckpoint:
    named: str  # as given at start
    path: str  # the pretrained_model folder (or hub id) it resolved to
    policy_type: str

    def selected_by(self, requested: str) -> bool:
        names = {self.named, self.path, os.path.realpath(self.named), os.path.realpath(self.path)}
        return requested in names or os.path.realpath(requested) in names


class ServedCheckpoints:
    """The allow-list: ``paths`` resolved, each of a type in ``served_types``."""

    def __init__(self, paths: list[str], served_types: tuple[str, ...]):
        if not paths:
            raise ValueError("Name the checkpoint to serve: --policy_path=<pretrained_model or run folder> (and "
                             "--policy_paths=[...] for more than one).")
        self.entries = []
        for named in dict.fromkeys(paths):
            try:
                path = resolve_pretrained_path(named)
            except FileNotFoundError as error:
                raise ValueError(f"Cannot serve {named}: {error}") from None
            policy_type = pretrained_policy_type(path)
            if policy_type not in served_types:
                raise ValueError(f"Cannot serve {named}: it is a {policy_type!r} policy; served types: "
                                 f"{list(served_types)}.")
            self.entries.append(ServedCheckpoint(named, path, policy_type))

    def find(self, requested: str) -> ServedCheckpoint:
        for entry in self.entries:
            if entry.selected_by(requested):
                return entry
        raise CheckpointNotServed(
            f"The checkpoint {requested!r} is not served here; this server serves "
            f"{', '.join(f'{e.named} ({e.policy_type})' for e in self.entries)} (its --policy_path / --policy_paths).")

    def __str__(self) -> str:
        return ", ".join(f"{e.named} -> {e.path} ({e.policy_type})" for e in self.entries)
