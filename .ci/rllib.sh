#!/usr/bin/env bash
# CI: the Ray RLlib smoke test and the env's PettingZoo API tests, in RLlib's own venv.
#
# Ray RLlib pins gymnasium (2.61: gymnasium==1.2.2) while the main venv has gymnasium 1.4, so
# this runs in .venv-rllib (RLLIB_VENV to put it elsewhere), created here if absent.  The CPU
# build of torch goes in first so that ray[rllib] does not pull the CUDA one.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${RLLIB_VENV:-.venv-rllib}
RAY_SPEC=${RAY_SPEC:-"ray[rllib]==2.61.0"}  # the tested version; RAY_SPEC="ray[rllib]" for the newest
TORCH_SPEC=${TORCH_SPEC:-"torch==2.13.0"}

start=$(date +%s)
if [ ! -x "$VENV/bin/python" ]; then
    echo "+ python3 -m venv $VENV"
    python3 -m venv "$VENV"
fi
PY="$VENV/bin/python"
echo "+ pip install $TORCH_SPEC, then $RAY_SPEC pettingzoo pytest -e ."
"$PY" -m pip install -q --disable-pip-version-check "$TORCH_SPEC"
"$PY" -m pip install -q --disable-pip-version-check "$RAY_SPEC" pettingzoo pytest -e .
"$PY" - <<'PY'
import gymnasium, pettingzoo, ray, torch
print(f"ray {ray.__version__}, gymnasium {gymnasium.__version__}, "
      f"pettingzoo {pettingzoo.__version__}, torch {torch.__version__}")
PY
echo "+ $PY -m pytest tests/test_rllib.py tests/test_env.py -q"
# a private Ray per test (address="local"), every Ray call bounded by the tests' own timeouts;
# the outer timeout is a last resort so that CI can never hang here
timeout 1200 "$PY" -m pytest tests/test_rllib.py tests/test_env.py -q -p no:cacheprovider
echo "rllib CI: $(( $(date +%s) - start )) s"
