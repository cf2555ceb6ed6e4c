"""``lerobot-imagine pipeline``: the whole method on one task, from nothing, on a CPU
(:mod:`lerobot_imagine.experiments.pipeline` says what each phase does).  Running the same
command again after a kill continues; a signal during the recording stops it with exit code
128 + the signal's number, the finished demonstrations saved.

    lerobot-imagine pipeline --config_path=configs/pipeline/cpu_quick.json
"""

from __future__ import annotations

import draccus

from lerobot_imagine.experiments.pipeline import PipelineConfig, run_pipeline
from lerobot_imagine.recording.record import Stopped


def main() -> None:
    cfg = draccus.parse(config_class=PipelineConfig)
    try:
        print(run_pipeline(cfg))
    except Stopped as exc:
        raise SystemExit(128 + exc.signum) from None


if __name__ == "__main__":
    main()
