#!/usr/bin/env bash
# Creates the LIBERO venv at .venv-libero (or $LIBERO_VENV), idempotently: run it again and it only
# checks. A --system-site-packages venv of the interpreter that runs this toolkit ($PYTHON, default
# python), so torch / torchrl / tensordict and the toolkit's other dependencies come from there,
# with requirements/libero.txt on top (robosuite 1.4.0 and mujoco 2.3.7 shadow the main ones) and
# this checkout installed into it without dependencies. See docs/libero.md.
#
#   scripts/libero_venv.sh                  # then: MUJOCO_GL=egl .venv-libero/bin/python -m pytest -m libero tests/envs/test_libero_sim.py
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=$(realpath -m "${LIBERO_VENV:-.venv-libero}")
PYTHON=${PYTHON:-python}
export PIP_DISABLE_PIP_VERSION_CHECK=1
REQ=requirements/libero.txt
STAMP="$VENV/.worldagen-requirements.sha256"

if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv --system-site-packages "$VENV"
fi
want=$(sha256sum "$REQ" | cut -d' ' -f1)
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$want" ]; then
    # pip then reports the system's worldagen-rl (mujoco 3.9.0, robosuite 1.5.2 pins) and mink as conflicts:
    # expected, the venv's own robosuite and mujoco shadow them on purpose
    "$VENV/bin/python" -m pip install -q -r "$REQ"
    echo "$want" > "$STAMP"
fi
# this checkout, editable, unless the venv already imports it from here
here=$(pwd -P)
found=$(cd / && "$VENV/bin/python" -c "import os, worldagen_rl; print(os.path.dirname(os.path.dirname(os.path.realpath(worldagen_rl.__file__))))" 2>/dev/null || true)
if [ "$found" != "$here" ]; then
    "$VENV/bin/python" -m pip install -q -e . --no-deps
fi
# the check: versions, and LIBERO's suites listed (torchrl before robosuite: the other order crashes when triton loads)
(cd / && MUJOCO_GL=${MUJOCO_GL:-egl} "$VENV/bin/python" - <<'PY'
import os
import torchrl
import worldagen_rl
import mujoco, numpy, robosuite, torch
from libero.libero import benchmark
from worldagen_rl.envs.libero_env import LIBERO_SUITES
missing = [s for s in LIBERO_SUITES if s not in benchmark.get_benchmark_dict()]
assert not missing, f"LIBERO lists no suite {missing}"
assert mujoco.__version__ == "2.3.7" and robosuite.__version__ == "1.4.0", (mujoco.__version__, robosuite.__version__)
print(f"LIBERO venv ready: worldagen_rl from {os.path.dirname(worldagen_rl.__file__)}, mujoco {mujoco.__version__}, "
      f"robosuite {robosuite.__version__}, numpy {numpy.__version__}, torch {torch.__version__}, torchrl {torchrl.__version__}")
PY
) 2>&1 | grep -v "robosuite WARNING"
