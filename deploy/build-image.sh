#!/usr/bin/env bash
# Builds the service's runtime image (default tag dr-marl-traffic:latest) without pulling any base
# image: a minimal root filesystem is assembled from what this machine has, then `docker build`
# of deploy/Dockerfile (FROM scratch) copies it in. Nothing is compiled inside a container.
#
# What goes in:
# - the workspace's release binaries: actor, learner, launcher, grpc-health (the health probe) and
#   scheduler when the workspace has that binary, without their debug sections; built first with `cargo build --release` unless
#   --bin-dir names a folder that already holds them;
# - every shared library `ldd` lists for them and for SUMO's `sumo` and `netconvert` (glibc, the
#   C++ runtime, the X11/GL libraries SUMO links, libsumocpp and the eclipse-sumo wheel's
#   `eclipse_sumo.libs/`), copied to the same paths, except that the wheel's site-packages folder
#   becomes /opt/sumo (so the binaries' `$ORIGIN/../../eclipse_sumo.libs` still resolves), and
#   glibc's Unicode iconv modules, which SUMO's XML parser loads at run time;
# - SUMO's XML schemas (data/xsd), configs/, /etc/passwd and /etc/group with the user `traffic`
#   (uid 10001), CA certificates, and /tmp.
# The actor was linked with libsumo's build-time folder on its runtime path; in the image
# LD_LIBRARY_PATH=/opt/sumo/sumo/lib64 points at the copy instead.
#
# Usage: deploy/build-image.sh [--tag NAME] [--bin-dir DIR]
# Prints one JSON line: the tag, the image size in bytes and the seconds the image build took.
set -euo pipefail
cd "$(dirname "$0")/.."
root_dir=$PWD
tag=dr-marl-traffic:latest
bin_dir=
while [[ $# -gt 0 ]]; do
  case "$1" in
    --tag) tag="${2:?--tag needs a value}"; shift 2 ;;
    --bin-dir) bin_dir="${2:?--bin-dir needs a value}"; shift 2 ;;
    *) echo "build-image.sh: unknown argument $1 (usage: build-image.sh [--tag NAME] [--bin-dir DIR])" >&2; exit 2 ;;
  esac
done
command -v docker >/dev/null || { echo "build-image.sh: docker is not installed" >&2; exit 1; }

started=$(date +%s.%N)
if [[ -z "$bin_dir" ]]; then
  ${CARGO:-cargo} build --release --workspace --bins
  bin_dir="${CARGO_TARGET_DIR:-$root_dir/target}/release"
fi

# SUMO as the actor finds it: SUMO_HOME, else the project's .venv (deploy/ensure-sumo.sh installs it).
sumo_home="${SUMO_HOME:-}"
if [[ -z "$sumo_home" || ! -x "$sumo_home/bin/sumo" ]]; then
  sumo_home=$(ls -d "$root_dir"/.venv/lib/python3*/site-packages/sumo 2>/dev/null | head -n1 || true)
fi
[[ -n "$sumo_home" && -x "$sumo_home/bin/sumo" && -x "$sumo_home/bin/netconvert" ]] ||
  { echo "build-image.sh: SUMO not found (set SUMO_HOME or run make sumo)" >&2; exit 1; }
sumo_home=$(realpath "$sumo_home")
site=$(dirname "$sumo_home")   # the wheel's site-packages: holds sumo/ and eclipse_sumo.libs/

stage=$(mktemp -d "${TMPDIR:-/tmp}/dr-marl-image.XXXXXX")
trap 'rm -rf "$stage"' EXIT
rootfs="$stage/rootfs"
writable="$stage/writable"
mkdir -p "$rootfs"/{usr/local/bin,opt/sumo/sumo/bin,opt/sumo/sumo/lib64,opt/sumo/sumo/data,etc/ssl/certs} \
  "$writable"/app/{.cache,target} "$writable"/data
install -d -m 1777 "$rootfs/tmp"

# Where a file of the host goes in the image.
image_path() {
  local path="$1"
  case "$path" in
    "$site"/*) echo "/opt/sumo/${path#"$site"/}" ;;
    *) echo "$path" ;;
  esac
}

# Copies an ELF file and every library ldd resolves for it.
copy_with_libs() {
  local file="$1" dest="$2"
  install -D -m 0755 "$file" "$rootfs$dest"
  local libs
  libs=$(ldd "$file") || { echo "build-image.sh: ldd failed on $file" >&2; exit 1; }
  if grep -q "not found" <<<"$libs"; then
    echo "build-image.sh: $file needs libraries this machine lacks:" >&2
    grep "not found" <<<"$libs" >&2
    exit 1
  fi
  # Lines look like `libX.so => /path/libX.so (0x…)` or `/lib64/ld-linux-x86-64.so.2 (0x…)`.
  local lib
  while read -r lib; do
    [[ -n "$lib" ]] || continue
    local target
    target=$(image_path "$lib")
    [[ -e "$rootfs$target" ]] || install -D -m 0755 "$(realpath "$lib")" "$rootfs$target"
  done < <(sed -nE 's/.*=> (\/[^ ]+) \(0x.*/\1/p; s/^[[:space:]]*(\/[^ ]+) \(0x.*/\1/p' <<<"$libs")
}

for name in actor learner launcher grpc-health act-bench scheduler; do
  if [[ -x "$bin_dir/$name" ]]; then
    copy_with_libs "$bin_dir/$name" "/usr/local/bin/$name"
    # The release profile keeps line tables (debug = 1) for backtraces; the image does without.
    strip --strip-debug "$rootfs/usr/local/bin/$name"
  elif [[ "$name" == actor || "$name" == learner || "$name" == grpc-health ]]; then
    echo "build-image.sh: $bin_dir/$name is missing (cargo build --release --workspace --bins)" >&2
    exit 1
  else
    echo "build-image.sh: no $name binary in $bin_dir; the image goes without it" >&2
  fi
done
for tool in sumo netconvert; do
  copy_with_libs "$sumo_home/bin/$tool" "$(image_path "$sumo_home/bin/$tool")"
done
# libsumocpp came in through the actor's ldd (the actor links it when the build found libsumo).
if ! ldd "$bin_dir/actor" | grep -q libsumocpp; then
  echo "build-image.sh: warning: this actor was built without libsumo; the image runs SUMO over TraCI" >&2
fi
cp -a "$sumo_home/data/xsd" "$rootfs/opt/sumo/sumo/data/"
# SUMO's XML parser (xerces-c) transcodes through glibc's iconv, which loads its Unicode modules
# at run time (ldd cannot see them): without them netconvert fails with "Could not load a
# transcoding service".
gconv=
for dir in /usr/lib/x86_64-linux-gnu/gconv /usr/lib64/gconv /usr/lib/gconv; do
  [[ -f "$dir/gconv-modules" ]] && { gconv=$dir; break; }
done
[[ -n "$gconv" ]] || { echo "build-image.sh: glibc's gconv modules not found" >&2; exit 1; }
mkdir -p "$rootfs$gconv"
cp -a "$gconv"/gconv-modules* "$gconv"/UNICODE.so "$gconv"/UTF-*.so "$gconv"/ISO8859-1.so "$rootfs$gconv/"

cp -a "$root_dir/configs" "$writable/app/configs"
cat >"$rootfs/etc/passwd" <<'PASSWD'
root:x:0:0:root:/root:/sbin/nologin
traffic:x:10001:10001:traffic:/app:/sbin/nologin
nobody:x:65534:65534:nobody:/nonexistent:/sbin/nologin
PASSWD
cat >"$rootfs/etc/group" <<'GROUP'
root:x:0:
traffic:x:10001:
nogroup:x:65534:
GROUP
echo "hosts: files dns" >"$rootfs/etc/nsswitch.conf"
if [[ -f /etc/ssl/certs/ca-certificates.crt ]]; then
  cp /etc/ssl/certs/ca-certificates.crt "$rootfs/etc/ssl/certs/"
fi

cp "$root_dir/deploy/Dockerfile" "$stage/Dockerfile"
DOCKER_BUILDKIT=0 docker build --quiet --tag "$tag" "$stage" >/dev/null
finished=$(date +%s.%N)
size=$(docker image inspect --format '{{.Size}}' "$tag")
printf '{"event":"image","tag":"%s","size_bytes":%s,"rootfs_bytes":%s,"build_s":%.1f}\n' \
  "$tag" "$size" "$(du -sb "$stage/rootfs" "$stage/writable" | awk '{s+=$1} END {print s}')" \
  "$(awk -v a="$started" -v b="$finished" 'BEGIN { print b - a }')"
