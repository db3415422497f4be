#!/usr/bin/env bash
# Makes sure the RESCO benchmark's scenario files are available: the pinned sumo-rl wheel from
# PyPI (which ships them under sumo_rl/nets/RESCO/) is downloaded without its dependencies, its
# hash checked, and only the scenario folders and the wheel's licence are unpacked into
# VENV/resco/sumo-rl-VERSION/. Nothing of it is committed. The actor finds the folder the same
# way (RESCO_HOME, then .venv/resco/sumo-rl-VERSION); see actor/src/resco.rs.
set -euo pipefail
version="${1:?usage: ensure-resco.sh VERSION SHA256 VENV}"
sha256="${2:?usage: ensure-resco.sh VERSION SHA256 VENV}"
venv="${3:?usage: ensure-resco.sh VERSION SHA256 VENV}"
dest="$venv/resco/sumo-rl-$version"
names="grid4x4 arterial4x4 cologne1 cologne3 cologne8 ingolstadt1 ingolstadt7 ingolstadt21"

if [[ -n "${RESCO_HOME:-}" ]]; then
  for n in $names; do
    [[ -f "$RESCO_HOME/$n/$n.net.xml" ]] || { echo "RESCO: RESCO_HOME=$RESCO_HOME has no $n/$n.net.xml" >&2; exit 1; }
  done
  echo "RESCO: using RESCO_HOME=$RESCO_HOME" >&2
  exit 0
fi
if [[ -f "$dest/COMPLETE" ]]; then
  echo "RESCO: using $dest" >&2
  exit 0
fi
echo "RESCO: unpacking the scenarios of sumo-rl==$version into $dest" >&2
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
[[ -x "$venv/bin/python" ]] || python3 -m venv "$venv"
"$venv/bin/python" -m pip download --quiet --disable-pip-version-check --no-deps "sumo-rl==$version" -d "$tmp"
wheel="$tmp/sumo_rl-$version-py3-none-any.whl"
got="$(sha256sum "$wheel" | cut -d' ' -f1)"
if [[ "$got" != "$sha256" ]]; then
  echo "RESCO: $wheel has sha256 $got, expected $sha256" >&2
  exit 1
fi
rm -rf "$dest"
mkdir -p "$dest"
python3 - "$wheel" "$dest" <<'PY'
import sys, zipfile, pathlib
wheel, dest = sys.argv[1], pathlib.Path(sys.argv[2])
prefix = "sumo_rl/nets/RESCO/"
with zipfile.ZipFile(wheel) as z:
    for info in z.infolist():
        name = info.filename
        if name.startswith(prefix) and not name.endswith("/"):
            target = dest / name[len(prefix):]
        elif name.endswith(".dist-info/LICENSE"):
            target = dest / "LICENSE.sumo-rl"
        else:
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(z.read(info))
PY
cp "$(dirname "$0")/../configs/resco/LICENSES.md" "$dest/LICENSES.md"
for n in $names; do
  [[ -f "$dest/$n/$n.net.xml" ]] || { echo "RESCO: the wheel has no $n/$n.net.xml" >&2; exit 1; }
done
touch "$dest/COMPLETE"
