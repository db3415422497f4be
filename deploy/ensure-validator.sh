#!/usr/bin/env bash
# Installs the pinned Kubernetes manifest validator (deploy/requirements-validate.txt) into the
# project's virtual environment when it is not there yet; tests/tests/manifests.rs runs it.
set -euo pipefail
venv="${1:?usage: ensure-validator.sh VENV}"
cd "$(dirname "$0")/.."
requirements=deploy/requirements-validate.txt
want=$(sed -n 's/^kubernetes-validate==//p' "$requirements")
if [[ -x "$venv/bin/kubernetes-validate" ]] && [[ "$("$venv/bin/kubernetes-validate" --version 2>/dev/null)" == *"$want"* ]]; then
  echo "validator: using kubernetes-validate $want in $venv" >&2
  exit 0
fi
echo "validator: installing kubernetes-validate $want into $venv" >&2
[[ -x "$venv/bin/python" ]] || python3 -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$requirements"
"$venv/bin/kubernetes-validate" --version >/dev/null ||
  { echo "validator: kubernetes-validate did not install into $venv" >&2; exit 1; }
