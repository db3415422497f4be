#!/usr/bin/env bash
# Makes sure SUMO is available, installing the pinned eclipse-sumo wheel from PyPI into the
# project's own virtual environment when neither SUMO_HOME nor a `sumo` on PATH is found.
# The actor finds SUMO the same way (SUMO_HOME, PATH, then .venv); see actor/src/install.rs.
set -euo pipefail
version="${1:?usage: ensure-sumo.sh VERSION VENV}"
venv="${2:?usage: ensure-sumo.sh VERSION VENV}"

if [[ -n "${SUMO_HOME:-}" && -x "$SUMO_HOME/bin/sumo" && -x "$SUMO_HOME/bin/netconvert" ]]; then
  echo "SUMO: using SUMO_HOME=$SUMO_HOME" >&2
  exit 0
fi
if command -v sumo >/dev/null 2>&1 && command -v netconvert >/dev/null 2>&1; then
  echo "SUMO: using $(command -v sumo)" >&2
  exit 0
fi
installed() {
  [[ -x "$venv/bin/python" ]] &&
    "$venv/bin/python" -c "import importlib.metadata as m, sys; sys.exit(m.version('eclipse-sumo') != '$version')" 2>/dev/null
}
if installed; then
  echo "SUMO: using eclipse-sumo $version in $venv" >&2
  exit 0
fi
echo "SUMO: installing eclipse-sumo==$version into $venv (neither SUMO_HOME nor sumo on PATH)" >&2
python3 -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "eclipse-sumo==$version"
installed || { echo "SUMO: eclipse-sumo $version did not install into $venv" >&2; exit 1; }
