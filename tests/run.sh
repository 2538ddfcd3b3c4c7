#!/usr/bin/env bash
# The whole test suite from nothing: a python3.12 virtual environment at $VENV (default .venv) if it is
# missing, the project with every extra and the test tools, then pytest on two workers. Extra arguments
# go to pytest (e.g. `bash tests/run.sh -m "not slow"` for the fast tier).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}

if [ ! -x "$VENV/bin/python" ]; then
  PY=""
  for cand in python3.12 "$HOME"/.pyenv/versions/3.12*/bin/python3.12 /usr/bin/python3.12 /usr/local/bin/python3.12; do
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null; then
      PY="$cand"
      break
    fi
  done
  [ -n "$PY" ] || { echo "tests/run.sh: no working python3.12 found (LeRobot 0.6.1 needs Python 3.12)" >&2; exit 1; }
  echo "tests/run.sh: creating $VENV with $("$PY" --version)"
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
fi
"$VENV/bin/python" -m pip install -q -e ".[all,test]"
# a second environment with the policy alone (no extras): tests/test_policy_only.py trains and evaluates in it
POLICY_ONLY=${VENV_POLICY_ONLY:-$VENV-policy-only}
if [ ! -x "$POLICY_ONLY/bin/python" ]; then
  "$("$VENV/bin/python" -c 'import sys; print(sys._base_executable)')" -m venv "$POLICY_ONLY"
  "$POLICY_ONLY/bin/python" -m pip install -q --upgrade pip
fi
"$POLICY_ONLY/bin/python" -m pip install -q -e .
export COT_POLICY_ONLY_PYTHON="$PWD/$POLICY_ONLY/bin/python"
export PATH="$PWD/$VENV/bin:$PATH"
# LeRobot decodes video with torchcodec, which needs FFmpeg's shared libraries; say so once (install nothing)
if ! "$VENV/bin/python" -c "import torchcodec.decoders" >/dev/null 2>&1; then
  echo "tests/run.sh: FFmpeg's shared libraries are missing (torchcodec does not load): video tests use PyAV" \
    "and skip the torchcodec case; install FFmpeg (e.g. apt-get install ffmpeg) to run it"
fi
ruff check .
# one torch thread per process: two workers each starting trainings with a thread per core oversubscribe
# the cores (two copies of one training test at once on the 2-core CI machine: one thread took 0.63 and, in a
# repeat, 0.94 of the time of torch's default)
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"
# two workers (the machine's cores); PYTEST_WORKERS=0 runs in this process (see tests/conftest.py);
# the slowest tests are listed at the end, to see where the suite's time goes
python -m pytest -q -n "${PYTEST_WORKERS:-2}" --dist loadgroup --durations=20 "$@"
