"""The demo of the README: ``lerobot-imagine demo`` as a real console script."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image


def test_demo_writes_contact_sheet_torque_plot_and_video(tmp_path):
    out = tmp_path / "demo"
    result = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-imagine"), "demo", "--task=PressButton", f"--output_dir={out}"],
        capture_output=True, text=True, timeout=600, env=dict(os.environ, MUJOCO_GL="egl"),
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "PressButton: success" in result.stdout
    for name in ("contact_sheet.png", "torque.png"):
        image = np.asarray(Image.open(out / name))
        assert image.shape[0] > 300 and image.shape[1] > 300 and image.std() > 10
    assert (out / "cameras.mp4").stat().st_size > 10_000


def test_cli_lists_commands_and_rejects_unknown_ones():
    cli = str(Path(sys.executable).parent / "lerobot-imagine")
    ok = subprocess.run([cli, "--help"], capture_output=True, text=True)
    assert ok.returncode == 0 and "demo" in ok.stdout
    bad = subprocess.run([cli, "fly"], capture_output=True, text=True)
    assert bad.returncode == 2 and "demo" in bad.stdout
