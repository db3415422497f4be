#!/usr/bin/env bash
# Installs the pinned Python gRPC client tools (deploy/requirements-pyclient.txt) into the
# project's virtual environment when they are not there yet; tests/tests/python_client.rs uses
# them to generate a client from proto/ and query the learner as a user's script would.
set -euo pipefail
venv="${1:?usage: ensure-pyclient.sh VENV}"
cd "$(dirname "$0")/.."
requirements=deploy/requirements-pyclient.txt
want=$(sed -n 's/^grpcio-tools==//p' "$requirements")
have=$("$venv/bin/python" -c 'import grpc_tools, importlib.metadata as m; print(m.version("grpcio-tools"))' 2>/dev/null || true)
if [[ "$have" == "$want" ]] && "$venv/bin/python" -c 'import grpc_reflection' 2>/dev/null; then
  echo "pyclient: using grpcio-tools $want in $venv" >&2
  exit 0
fi
echo "pyclient: installing grpcio, grpcio-tools and grpcio-reflection $want into $venv" >&2
[[ -x "$venv/bin/python" ]] || python3 -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$requirements"
"$venv/bin/python" -c 'import grpc, grpc_tools.protoc, grpc_reflection' ||
  { echo "pyclient: the gRPC client tools did not install into $venv" >&2; exit 1; }
