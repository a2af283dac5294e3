#!/usr/bin/env bash
# Installs CALVIN's simulator (calvin_env, not on PyPI) into .venv: `make calvin [CALVIN_SRC=PATH]`.
#
# PATH is a calvin_env git clone (installed editable where it is) or a tarball of one (extracted into
# .venv/src/, a writable place). Default: $CALVIN_SRC, else the vendored ../shared/vendor/calvin_env-*.tar.gz.
# calvin_env's own requirements come from PyPI (gym 0.26, hydra with its colorlog plugin, numba, ...).
# calvin_env reads its git commit at start-up, so the folder must be a git repository with its .git.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
[ -x "$PY" ] || { echo "calvin: .venv is missing; run 'make setup' first" >&2; exit 1; }

SRC="${1:-${CALVIN_SRC:-}}"
if [ -z "$SRC" ]; then
  # the project's vendored copy: beside the checkout, or the workplace's shared folder (where CI's clone lives elsewhere)
  SRC=$(ls ../shared/vendor/calvin_env-*.tar.gz /work/shared/vendor/calvin_env-*.tar.gz 2>/dev/null | head -n 1 || true)
  if [ -z "$SRC" ]; then
    cat >&2 <<'TXT'
calvin: no calvin_env source given and no vendored tarball found (../shared/vendor/calvin_env-*.tar.gz).
calvin: clone it and pass the clone:
    git clone --recursive https://github.com/mees/calvin_env.git /path/to/calvin_env
    make calvin CALVIN_SRC=/path/to/calvin_env
TXT
    exit 1
  fi
fi
[ -e "$SRC" ] || { echo "calvin: $SRC does not exist (expected a calvin_env clone or a .tar.gz of one)" >&2; exit 1; }

if [ -d "$SRC" ]; then
  DIR=$(cd "$SRC" && pwd)
else
  case "$SRC" in
    *.tar.gz|*.tgz|*.tar) ;;
    *) echo "calvin: $SRC is neither a folder nor a .tar.gz/.tgz/.tar archive" >&2; exit 1 ;;
  esac
  DIR="$(pwd)/.venv/src/calvin_env"
  SUM=$(sha256sum "$SRC" | cut -d' ' -f1)
  if [ ! -f "$DIR/setup.py" ] || [ "$(cat "$DIR/.limt-source-sha256" 2>/dev/null)" != "$SUM" ]; then
    echo "calvin: extracting $SRC into .venv/src/calvin_env"
    TMP=$(mktemp -d "$(pwd)/.venv/src.XXXXXX")
    tar xf "$SRC" -C "$TMP" || { rm -rf "$TMP"; echo "calvin: $SRC is not a readable tar archive" >&2; exit 1; }
    FOUND=$(find "$TMP" -maxdepth 3 -name setup.py -path "*calvin_env*" -not -path "*/tacto/*" | head -n 1 || true)
    [ -n "$FOUND" ] || { rm -rf "$TMP"; echo "calvin: $SRC holds no calvin_env checkout (no calvin_env/setup.py)" >&2; exit 1; }
    mkdir -p .venv/src
    rm -rf "$DIR"
    mv "$(dirname "$FOUND")" "$DIR"
    rm -rf "$TMP"
    echo "$SUM" > "$DIR/.limt-source-sha256"
  fi
fi

missing=()
[ -f "$DIR/setup.py" ] || missing+=("setup.py")
[ -d "$DIR/calvin_env" ] || missing+=("calvin_env/ (the package)")
[ -f "$DIR/conf/config_data_collection.yaml" ] || missing+=("conf/config_data_collection.yaml")
[ -f "$DIR/conf/tasks/new_playtable_tasks.yaml" ] || missing+=("conf/tasks/new_playtable_tasks.yaml")
[ -d "$DIR/data/calvin_table_D" ] || missing+=("data/calvin_table_D/ (scene D's assets)")
[ -d "$DIR/data/franka_panda" ] || missing+=("data/franka_panda/")
if [ ${#missing[@]} -gt 0 ]; then
  echo "calvin: $DIR is not a complete calvin_env checkout; missing: ${missing[*]}" >&2
  exit 1
fi
if ! git -C "$DIR" rev-parse --git-dir >/dev/null 2>&1; then
  echo "calvin: $DIR is not a git repository; calvin_env reads its own commit at start-up (PlayTableSimEnv)." >&2
  echo "calvin: use a git clone (git clone --recursive https://github.com/mees/calvin_env.git) or 'git init' it." >&2
  exit 1
fi

echo "calvin: installing calvin_env's requirements from PyPI (gym 0.26, hydra-core, hydra-colorlog, numba, ...)"
# numpy stays below 2.3 for pybullet 3.2.7; the headless OpenCV replaces the opencv-python calvin_env declares.
PIN=(-c constraints.txt); [ "${LIMT_UNPINNED:-0}" = 1 ] && PIN=()
"$PY" -m pip install -q "${PIN[@]}" "numpy<2.3" "gym==0.26.2" "hydra-core>=1.1" omegaconf hydra-colorlog numpy-quaternion numba \
  scipy opencv-python-headless cloudpickle gitpython matplotlib pandas 2>&1 | grep -v "is ignored" || true
echo "calvin: installing calvin_env (editable) from $DIR"
"$PY" -m pip install -q --no-deps -e "$DIR" 2>&1 | grep -v "is ignored" || true

echo "calvin: checking that scene D builds and steps"
"$PY" - <<'PY'
import sys
from limt_lerobot.envs.calvin import CalvinNotInstalledError, check_calvin_install
try:
    print("calvin: " + check_calvin_install())
except CalvinNotInstalledError as exc:
    print(f"calvin: the install does not work: {exc}", file=sys.stderr)
    sys.exit(1)
PY
touch .venv/.calvin-installed
echo "calvin: done (the CALVIN tests now run against calvin_env; --env.type=calvin works)"
