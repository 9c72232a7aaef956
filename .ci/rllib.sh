#!/usr/bin/env bash
# CI: the Ray RLlib smoke test and the env's PettingZoo API tests, in RLlib's own venv.
#
# Ray RLlib pins gymnasium (2.61: gymnasium==1.2.2) while the main venv has gymnasium 1.4, so
# this runs in .venv-rllib (RLLIB_VENV to put it elsewhere), created here if absent.  The CPU
# build of torch goes in first so that ray[rllib] does not pull the CUDA one.
#
# `bash .ci/rllib.sh [setup|test]`: only the venv, or only the tests (.ci/run overlaps every
# venv's set-up with the main suite); no argument: both.
set -euo pipefail
cd "$(dirname "$0")/.."
PHASE=${1:-all}
case $PHASE in all|setup|test) ;; *) echo "usage: $0 [setup|test]" >&2; exit 2;; esac

VENV=${RLLIB_VENV:-.venv-rllib}
RAY_SPEC=${RAY_SPEC:-"ray[rllib]==2.61.0"}  # the tested version; RAY_SPEC="ray[rllib]" for the newest
TORCH_SPEC=${TORCH_SPEC:-"torch==2.13.0"}

start=$(date +%s)
PY="$VENV/bin/python"
if [ "$PHASE" != test ]; then
    [ -x "$PY" ] || { echo "+ python3 -m venv $VENV"; python3 -m venv "$VENV"; }
    echo "+ pip install $TORCH_SPEC, then $RAY_SPEC pettingzoo pytest"
    "$PY" -m pip install -q --disable-pip-version-check "$TORCH_SPEC"
    "$PY" -m pip install -q --disable-pip-version-check "$RAY_SPEC" pettingzoo pytest
    "$PY" - <<'PY'
import gymnasium, pettingzoo, ray, torch
print(f"ray {ray.__version__}, gymnasium {gymnasium.__version__}, "
      f"pettingzoo {pettingzoo.__version__}, torch {torch.__version__}")
PY
    echo "rllib CI set-up: $(( $(date +%s) - start )) s"
fi
[ "$PHASE" = setup ] && exit 0
# the project last: its editable install writes formation_env.egg-info into the checkout, which
# the main venv's install (running meanwhile under .ci/run) writes too
gymnasium_version() { "$PY" -c 'import gymnasium; print(gymnasium.__version__)'; }
pinned=$(gymnasium_version)
echo "+ pip install -e ."
flock . "$PY" -m pip install -q --disable-pip-version-check -e .  # (locked: see .ci/benchmarl.sh)
# installed after Ray, the project must not move Ray's gymnasium pin
if [ "$(gymnasium_version)" != "$pinned" ]; then
    echo "rllib CI: installing -e . moved gymnasium off Ray's $pinned" >&2
    exit 1
fi
echo "+ $PY -m pytest tests/test_rllib.py tests/test_env.py -q"
# a private Ray per test (address="local"), every Ray call bounded by the tests' own timeouts;
# the outer timeout is a last resort so that CI can never hang here
timeout 1200 "$PY" -m pytest tests/test_rllib.py tests/test_env.py -q -p no:cacheprovider
echo "rllib CI: $(( $(date +%s) - start )) s"
