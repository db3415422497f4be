#!/usr/bin/env bash
# Installs the pinned TensorBoard (deploy/requirements-tensorboard.txt) into the project's
# virtual environment when it is not there yet: `make tensorboard` runs it, and
# tests/tests/pipeline.rs reads the smoke pipeline's event files with its own reader.
set -euo pipefail
venv="${1:?usage: ensure-tensorboard.sh VENV}"
cd "$(dirname "$0")/.."
requirements=deploy/requirements-tensorboard.txt
want=$(sed -n 's/^tensorboard==//p' "$requirements")
have=$("$venv/bin/python" -c 'import importlib.metadata as m; print(m.version("tensorboard"))' 2>/dev/null || true)
if [[ "$have" == "$want" ]] && "$venv/bin/python" -c 'from tensorboard.backend.event_processing import event_accumulator' 2>/dev/null; then
  echo "tensorboard: using $want in $venv" >&2
  exit 0
fi
echo "tensorboard: installing $want into $venv" >&2
[[ -x "$venv/bin/python" ]] || python3 -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$requirements"
"$venv/bin/python" -c 'from tensorboard.backend.event_processing import event_accumulator' ||
  { echo "tensorboard: did not install into $venv" >&2; exit 1; }
