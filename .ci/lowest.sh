#!/usr/bin/env bash
# CI: the package at the lowest versions pyproject.toml says it supports (every core floor),
# with AgileRL, which needs a PettingZoo below 1.27 (one without a registry), in one venv.
#
# numpy, scipy, gymnasium and pettingzoo at their floors, numba at the `fast` extra's floor,
# in .venv-lowest (LOWEST_VENV to put it elsewhere).  The env's tests run on the numpy
# backend: numba 0.60 with numpy 1.24 matches the numpy code only to the last bits (up to
# 1e-15), not bit for bit, so tests/test_kernels.py's bit-for-bit check is left to the main
# venv (README, "Determinism").
#
# AgileRL 2.58 (pettingzoo>=1.23.1,<1.27, tensordict==0.13) goes in without its dependencies
# plus what its vector env imports: its full set (jax, minari[all], wandb,
# google-cloud-storage, ...) did not finish resolving within 17 minutes here, and it asks for
# numpy>=2 although AsyncPettingZooVecEnv runs on numpy 1.24 (tests/test_agilerl.py).  The CPU
# build of torch goes in first.
#
# `bash .ci/lowest.sh [setup|test]`: only the venv, or only the tests (.ci/run overlaps every
# venv's set-up with the main suite); no argument: both.
set -euo pipefail
cd "$(dirname "$0")/.."
PHASE=${1:-all}
case $PHASE in all|setup|test) ;; *) echo "usage: $0 [setup|test]" >&2; exit 2;; esac

VENV=${LOWEST_VENV:-.venv-lowest}
start=$(date +%s)
PY="$VENV/bin/python"
PIP=("$PY" -m pip install -q --disable-pip-version-check)
if [ "$PHASE" != test ]; then
    [ -x "$PY" ] || { echo "+ python3 -m venv $VENV"; python3 -m venv "$VENV"; }
    LOWEST=(numpy==1.24.4 scipy==1.10.1 gymnasium==1.0.0 pettingzoo==1.24.0 numba==0.60.0)
    echo "+ pip install torch==2.13.0, ${LOWEST[*]} ..., agilerl==2.58.0 --no-deps; then -e . --no-deps"
    "${PIP[@]}" torch==2.13.0
    "${PIP[@]}" "${LOWEST[@]}" pytest hypothesis pyyaml
    "${PIP[@]}" --no-deps agilerl==2.58.0
    "${PIP[@]}" "${LOWEST[@]}" tensordict==0.13.0 lazy_loader accelerate  # AgileRL's vector env
    "$PY" - <<'PY'
from importlib.metadata import version
print(", ".join(f"{p} {version(p)}" for p in ("numpy", "scipy", "gymnasium", "pettingzoo",
                                                "numba", "agilerl", "torch")))
PY
    echo "lowest-versions + AgileRL CI set-up: $(( $(date +%s) - start )) s"
fi
[ "$PHASE" = setup ] && exit 0
# the project last (its editable install writes into the checkout; see .ci/rllib.sh), without
# its dependencies: the floors above are what it runs on
echo "+ pip install --no-deps -e ."
flock . "${PIP[@]}" --no-deps -e .  # (locked: see .ci/benchmarl.sh)
echo "+ FORMATION_ENV_BACKEND=numpy $PY -m pytest tests/test_env.py tests/test_scenario.py tests/test_agilerl.py -q"
FORMATION_ENV_BACKEND=numpy timeout 900 "$PY" -m pytest tests/test_env.py tests/test_scenario.py \
    tests/test_agilerl.py -q -p no:cacheprovider
echo "lowest-versions + AgileRL CI: $(( $(date +%s) - start )) s"
