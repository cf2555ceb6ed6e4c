"""``lerobot-imagine record``: record PIPER episodes as a LeRobotDataset.

The options are :class:`~lerobot_imagine.recording.record.PiperRecordConfig`'s (``--robot.*``,
``--teleop.*``, ``--dataset.*``, ``--keep``, ``--resume``); what the recorder does is
documented in :mod:`lerobot_imagine.recording.record`.  This module turns its ways of
stopping into messages and exit codes: a signal exits 128 + its number, Ctrl-C 130, a
refused push, an empty recording, a locked dataset, a dropped CAN bus or a failed write 1;
in every case every finished episode is saved.
"""

from __future__ import annotations

import logging
import sys

from lerobot_imagine.config_parsing import parse_or_exit
from lerobot_imagine.recording.episode_store import DatasetLocked
from lerobot_imagine.recording.record import (
    NothingRecorded,
    PiperRecordConfig,
    PushError,
    Stopped,
    dataset_root,
    record,
)
from lerobot_imagine.robots import PiperFeedbackLost


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    if not any(arg.startswith(("--robot.type", "--config_path")) for arg in sys.argv[1:]):
        sys.argv.append("--robot.type=piper_sim")  # so --robot.task=... alone keeps meaning the simulator
    cfg = parse_or_exit(PiperRecordConfig)
    try:
        record(cfg)
    except Stopped as exc:
        print(f"Stopped by {exc}: every finished episode is saved; --resume=true appends more.")
        raise SystemExit(128 + exc.signum) from None
    except KeyboardInterrupt:
        print("Interrupted: every finished episode is saved; --resume=true appends more.")
        raise SystemExit(130) from None
    except (PushError, NothingRecorded, DatasetLocked) as exc:
        print(exc)
        raise SystemExit(1) from None
    except PiperFeedbackLost as exc:
        print(f"{exc} The episode in progress was dropped; every finished episode is saved at {dataset_root(cfg)} "
              f"(--resume=true appends more).")
        raise SystemExit(1) from None
    except OSError as exc:
        print(f"Writing the dataset failed ({exc}). Every finished episode is saved at {dataset_root(cfg)}; "
              f"fix the cause (free disk space?) and append with --resume=true.")
        raise SystemExit(1) from None
