#!/usr/bin/env bash
# CI: BenchMARL on the env (formation_env.adapters.benchmarl), in its own venv.
#
# BenchMARL 1.5.2 pins torchrl<0.12 (so tensordict<0.12), while the main venv has torchrl 0.15,
# so it gets .venv-benchmarl (BENCHMARL_VENV to put it elsewhere).  The CPU build of torch goes
# in first; BenchMARL itself is installed without its dependencies because it lists torchvision
# and av, which it does not import for this use and whose PyPI builds need another torch
# (torchvision 0.29 pulls torch 2.14, a CUDA build).  Tianshou 2.1 goes in the same venv (its
# requirements sit next to these pins; in the main venv it would add pandas and h5py to the dev
# install), for tests/test_tianshou.py.
#
# `bash .ci/benchmarl.sh [setup|test]`: only the venv, or only the tests (.ci/run overlaps every
# venv's set-up with the main suite); no argument: both.
set -euo pipefail
cd "$(dirname "$0")/.."
PHASE=${1:-all}
case $PHASE in all|setup|test) ;; *) echo "usage: $0 [setup|test]" >&2; exit 2;; esac

VENV=${BENCHMARL_VENV:-.venv-benchmarl}
start=$(date +%s)
PY="$VENV/bin/python"
PIP=("$PY" -m pip install -q --disable-pip-version-check)
if [ "$PHASE" != test ]; then
    [ -x "$PY" ] || { echo "+ python3 -m venv $VENV"; python3 -m venv "$VENV"; }
    echo "+ pip install torch==2.13.0, torchrl==0.11.1 tensordict==0.11.0 hydra-core, benchmarl==1.5.2 --no-deps, tianshou==2.1.0; then -e ."
    "${PIP[@]}" torch==2.13.0
    "${PIP[@]}" torchrl==0.11.1 tensordict==0.11.0 hydra-core tqdm pytest scipy
    "${PIP[@]}" --no-deps benchmarl==1.5.2
    "${PIP[@]}" tianshou==2.1.0
    "$PY" - <<'PY'
import benchmarl, tensordict, tianshou, torch, torchrl
print(f"benchmarl {benchmarl.__version__}, torchrl {torchrl.__version__}, "
      f"tensordict {tensordict.__version__}, tianshou {tianshou.__version__}, "
      f"torch {torch.__version__}")
PY
    # the project too, so that the venv is usable after `setup` alone (README's BenchMARL block)
    echo "+ pip install -e ."
    flock . "${PIP[@]}" -e .  # (locked: see below)
    echo "benchmarl CI set-up: $(( $(date +%s) - start )) s"
fi
[ "$PHASE" = setup ] && exit 0
# the project last (its editable install writes into the checkout; see .ci/rllib.sh)
echo "+ pip install -e ."
flock . "${PIP[@]}" -e .  # (the checkout locked: .ci/run runs the clients side by side)
echo "+ $PY -m pytest tests/test_benchmarl.py tests/test_torchrl.py tests/test_tianshou.py -q"
timeout 900 "$PY" -m pytest tests/test_benchmarl.py tests/test_torchrl.py tests/test_tianshou.py -q \
    -p no:cacheprovider
echo "benchmarl CI: $(( $(date +%s) - start )) s"
