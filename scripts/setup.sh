#!/usr/bin/env bash
# Prepare a fresh machine: system libraries for headless rendering, a Python 3.12
# virtual environment in .venv, and the project with its locked dependencies.
# Safe to run again: it skips what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."

# Headless OpenGL through EGL (Mesa's software renderer when there is no GPU).
if ! ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1'; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1 libgles2 libgl1-mesa-dri >/dev/null
    else
        echo "setup: libEGL is missing; install libegl1 and libgl1-mesa-dri (Debian/Ubuntu) for headless rendering" >&2
        exit 1
    fi
fi

# FFmpeg's shared libraries, so LeRobot decodes videos with torchcodec instead of printing a
# traceback and falling back to pyav in every process.
if ! ldconfig -p 2>/dev/null | grep -q 'libavcodec.so'; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
            libavcodec59 libavformat59 libavutil57 libswscale6 libswresample4 libavdevice59 libavfilter8 >/dev/null; } \
            || echo "setup: could not install FFmpeg's shared libraries; videos will be decoded with pyav" >&2
    else
        echo "setup: FFmpeg's shared libraries are missing (Debian/Ubuntu: libavcodec59 libavformat59 libavutil57" \
             "libswscale6 libswresample4 libavdevice59 libavfilter8); videos will be decoded with pyav" >&2
    fi
fi

PYTHON="${PYTHON:-python3.12}"
if ! "$PYTHON" --version >/dev/null 2>&1 && command -v pyenv >/dev/null; then
    # pyenv shims need a version chosen; take the newest installed 3.12.
    PYENV_VERSION="$(pyenv versions --bare | grep -E '^3\.12' | tail -n 1)"
    export PYENV_VERSION
fi
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
if [ ! -f .venv/.installed ] || [ requirements.lock -nt .venv/.installed ] || [ pyproject.toml -nt .venv/.installed ]; then
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -c requirements.lock -e ".[test]"
    touch .venv/.installed
fi
