#!/usr/bin/env bash
# CI: the package as PyPI would get it.  Builds the wheel and the sdist (`python -m build`),
# checks their metadata (`twine check`) and that both carry every scenario file
# (formation_env/scenario/files/**), then installs the wheel alone in a fresh venv and loads
# the built-in "paper" scenario and steps its env there (outside the checkout).
#
# `bash .ci/package.sh [PYTHON]`: PYTHON with build and twine (the dev extra); default
# .venv/bin/python.  Everything goes in a temporary directory, removed at the end.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-.venv/bin/python}
start=$(date +%s)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
echo "+ python -m build --outdir $tmp/dist ."
"$PY" -m build --outdir "$tmp/dist" . >"$tmp/build.log" 2>&1 || { cat "$tmp/build.log"; exit 1; }
echo "+ twine check $tmp/dist/*"
"$PY" -m twine check --strict "$tmp"/dist/*
want=$(cd formation_env && find scenario/files -type f \( -name '*.toml' -o -name '*.yaml' \) | sort)
"$PY" - "$tmp/dist" "$want" <<'PY'
import sys, tarfile, zipfile
from pathlib import Path
dist, want = Path(sys.argv[1]), sys.argv[2].split()
wheel = zipfile.ZipFile(next(dist.glob("*.whl"))).namelist()
sdist = tarfile.open(next(dist.glob("*.tar.gz"))).getnames()
for kind, names in (("wheel", wheel), ("sdist", sdist)):
    missing = [w for w in want if not any(n.endswith("formation_env/" + w) for n in names)]
    assert not missing, f"{kind} lacks {missing}"
print(f"wheel and sdist carry the {len(want)} scenario files")
PY
echo "+ python3 -m venv $tmp/venv && pip install <the wheel>"
python3 -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q --disable-pip-version-check "$tmp"/dist/*.whl
(cd "$tmp" && "$tmp/venv/bin/python" -c '
import numpy as np, formation_env
assert "site-packages" in formation_env.__file__, formation_env.__file__
env = formation_env.parallel_env("paper")
env.reset(seed=0)
env.step({a: np.zeros(2) for a in env.agents})
print("installed wheel:", formation_env.load_scenario("paper").name, sorted(formation_env.builtin_scenarios()))
')
echo "package CI: $(( $(date +%s) - start )) s"
