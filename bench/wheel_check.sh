#!/usr/bin/env bash
# The built wheel installs into a fresh virtualenv (torch 2.13.0 CPU first, as `make install` does)
# and its `avi-orch check` runs there, outside the checkout. CI runs it (`make wheel-check`).
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$PWD
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
# built from a copy of the tracked files, so the checkout gets no build/ or egg-info
mkdir "$tmp/src"
git ls-files -z | xargs -0 cp --parents -t "$tmp/src"
.venv/bin/python -m build --wheel --outdir "$tmp/dist" "$tmp/src" > "$tmp/build.log" 2>&1 || { tail -20 "$tmp/build.log"; exit 1; }
python3 -m venv "$tmp/venv"
"$tmp/venv/bin/pip" install --quiet torch==2.13.0
"$tmp/venv/bin/pip" install --quiet "$tmp"/dist/avi_orch-*.whl
cd "$tmp"
"$tmp/venv/bin/avi-orch" check "$repo/jobs/nine_rooms.toml"
"$tmp/venv/bin/python" - <<'PY'
import avi_orch, pathlib
where = pathlib.Path(avi_orch.__file__)
assert "site-packages" in where.parts, f"avi_orch imported from {where}, not from the wheel"
assert (where.parent / "py.typed").exists(), "the wheel lacks py.typed"
print(f"wheel OK: avi_orch {avi_orch.__version__} from {where.parent}")
PY
