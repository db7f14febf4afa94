#!/usr/bin/env bash
# The nuplan-devkit beside the project, in its own venv: setup_devkit.sh DIR [DEVKIT_GIT_DIR]
#
#   DIR/devkit  the devkit's sources at commit e9241677997dd86bfc0bcd44817ab04fe631405b (never inside the project)
#   DIR/venv    CPython 3.11 with requirements-devkit.txt and the devkit installed with --no-deps -e
#
# DEVKIT_GIT_DIR is a git directory holding that commit: the project's mirror (the fetch tool's
# /work/.mirror/motional+nuplan-devkit/repo) or a clone (git clone https://github.com/motional/nuplan-devkit).
# Without it the script clones from GitHub.
set -euo pipefail
DIR=${1:?usage: setup_devkit.sh DIR [DEVKIT_GIT_DIR]}
GIT_DIR=${2:-}
COMMIT=e9241677997dd86bfc0bcd44817ab04fe631405b
HERE=$(cd "$(dirname "$0")" && pwd)
PY=${PYTHON:-python3.11}
mkdir -p "$DIR"
DIR=$(cd "$DIR" && pwd)
if [ ! -f "$DIR/devkit/setup.py" ]; then
  if [ -z "$GIT_DIR" ]; then
    git clone --quiet https://github.com/motional/nuplan-devkit "$DIR/devkit-clone"
    GIT_DIR="$DIR/devkit-clone/.git"
  fi
  mkdir -p "$DIR/devkit"
  git --git-dir="$GIT_DIR" archive "$COMMIT" | tar -x -C "$DIR/devkit"
fi
if [ ! -x "$DIR/venv/bin/python" ]; then
  "$PY" -m venv "$DIR/venv"
fi
"$DIR/venv/bin/pip" install -q -r "$HERE/requirements-devkit.txt"
"$DIR/venv/bin/pip" install -q --no-deps -e "$DIR/devkit"
"$DIR/venv/bin/python" -c "import nuplan, numpy, shapely; print('devkit ready:', nuplan.__file__, 'numpy', numpy.__version__, 'shapely', shapely.__version__)"
