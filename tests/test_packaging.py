"""The project installs as a normal package, not only as an editable checkout: a wheel built
from the source tree holds every module, the presets and the simulator's models, and the
installed copy finds its presets and scenes from any working directory."""

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

from support.console import ENV

ROOT = Path(__file__).resolve().parents[1]


def test_a_wheel_installs_every_module_preset_and_scene_and_finds_them_from_anywhere(tmp_path):
    source = tmp_path / "source"  # a copy, so the build leaves nothing in the checkout
    shutil.copytree(ROOT / "src", source / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, source / name)
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                            "-w", str(tmp_path / "wheel"), str(source)], capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr[-3000:]
    wheel = next((tmp_path / "wheel").glob("lerobot_policy_imagine-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = {str(path.relative_to(ROOT / "src")) for path in (ROOT / "src").rglob("*")
                if path.suffix in (".py", ".json", ".xml") and "egg-info" not in str(path)}
    assert expected - names == set()

    site = tmp_path / "site"
    installed = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site),
                                str(wheel)], capture_output=True, text=True, timeout=300)
    assert installed.returncode == 0, installed.stderr[-3000:]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    code = ("import lerobot_imagine, lerobot_policy_imagine\n"
            "from lerobot_imagine.configs import find_preset\n"
            "from lerobot_imagine.envs import PiperEnv\n"
            "print(lerobot_imagine.__file__)\n"
            "print(find_preset('configs/vtlwm/cpu.json'))\n"
            "env = PiperEnv(task='PressButton', observation_height=32, observation_width=32)\n"
            "env.reset(seed=0)\n"
            "print('scene', env.observation_space['agent_pos'].shape)\n")
    result = subprocess.run([sys.executable, "-c", code], cwd=elsewhere, capture_output=True, text=True, timeout=300,
                            env=dict(ENV, PYTHONPATH=str(site)))
    assert result.returncode == 0, result.stderr[-3000:]
    module, preset, scene = result.stdout.strip().splitlines()[-3:]
    assert Path(module).is_relative_to(site) and Path(preset).is_relative_to(site)
    assert scene == "scene (14,)"
