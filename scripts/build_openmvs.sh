#!/usr/bin/env bash
# Build OpenMVS 2.3.0 (CPU only, no viewer) into limbscan's cache folder, where limbscan
# finds it (after PATH and $OPENMVS_BIN):
#
#   ${LIMBSCAN_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/limbscan}/openmvs/2.3.0/bin
#
# Usage: scripts/build_openmvs.sh [SOURCE]
#   SOURCE  a folder holding openMVS-2.3.0.tar.gz and vcglib-658ba36d.tar.gz, or a URL
#           serving both (default: ../shared/vendor/ next to the repository).
# Installs the Debian build packages it needs with apt-get (sudo when not root). Takes
# 12-25 minutes on 2 cores: run it once per machine, never in CI. A second run with the
# binaries in place and a matching STAMP does nothing. The build happens in a temporary
# folder and is moved into place only when all four programs built and start.
# Environment: LIMBSCAN_CACHE (cache root), OPENMVS_JOBS (make -j, default nproc),
# OPENMVS_FORCE=1 (rebuild even when up to date), OPENMVS_ANY_ARCHIVE=1 (accept archives
# whose sha256 differs from the vendored ones), OPENMVS_NO_APT=1 (never call apt-get).
set -euo pipefail

VERSION=2.3.0
OPENMVS_ARCHIVE=openMVS-2.3.0.tar.gz
OPENMVS_SHA256=4c48644e7f927b092fc9e56e9c11b905ce4008ea80dde98ff4aec0de24773d6f
VCG_ARCHIVE=vcglib-658ba36d.tar.gz
VCG_SHA256=fb9eb9fc29ab33e3dae10d609473bc44fb9a3f8260d2233cefe9ad89bd43b113
TOOLS=(InterfaceCOLMAP DensifyPointCloud ReconstructMesh RefineMesh)
CMAKE_OPTIONS=(-DCMAKE_BUILD_TYPE=Release -DOpenMVS_USE_CUDA=OFF -DOpenMVS_USE_OPENGL=OFF
               -DOpenMVS_USE_PYTHON=OFF -DOpenMVS_USE_BREAKPAD=OFF -DOpenMVS_USE_CERES=OFF
               -DOpenMVS_ENABLE_TESTS=OFF -DOpenMVS_BUILD_TOOLS=ON -DBUILD_SHARED_LIBS=OFF)
APT_PACKAGES=(g++ make cmake libboost-iostreams-dev libboost-program-options-dev
              libboost-system-dev libboost-serialization-dev libopencv-dev libcgal-dev
              libeigen3-dev libjpeg-dev libpng-dev libtiff-dev)

die() { echo "build_openmvs: error: $*" >&2; exit 1; }
say() { echo "build_openmvs: $*" >&2; }  # progress on stderr, the bin folder on stdout

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
source_arg="${1:-$here/../../shared/vendor}"
cache="${LIMBSCAN_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/limbscan}"
root="$cache/openmvs"
dest="$root/$VERSION"
log="$root/build-$VERSION.log"
# what the binaries depend on; a STAMP with another key means a rebuild
key="$(printf '%s\n' "openmvs $VERSION" "$OPENMVS_SHA256" "$VCG_SHA256" "${CMAKE_OPTIONS[*]}" \
       "${TOOLS[*]}" | sha256sum | cut -c1-16)"

up_to_date() {
    [[ -f "$dest/STAMP" ]] && grep -qx "key: $key" "$dest/STAMP" || return 1
    local t
    for t in "${TOOLS[@]}"; do [[ -x "$dest/bin/$t" ]] || return 1; done
}

mkdir -p "$root"
if [[ "${OPENMVS_FORCE:-0}" != 1 ]] && up_to_date; then
    say "OpenMVS $VERSION is already built (STAMP key $key); nothing to do"
    echo "$dest/bin"
    exit 0
fi

# one build at a time per cache folder
exec 9>"$root/.lock"
if command -v flock >/dev/null; then
    flock -n 9 || die "another build_openmvs.sh is running on $root (lock $root/.lock)"
fi

# --- build packages --------------------------------------------------------------------
missing=()
if command -v dpkg-query >/dev/null; then
    for p in "${APT_PACKAGES[@]}"; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" \
            || missing+=("$p")
    done
fi
if [[ "$source_arg" =~ ^https?:// ]] && ! command -v curl >/dev/null && ! command -v wget >/dev/null; then
    missing+=(curl ca-certificates)
fi
if ((${#missing[@]})); then
    if [[ "${OPENMVS_NO_APT:-0}" == 1 ]] || ! command -v apt-get >/dev/null; then
        die "missing build packages: ${missing[*]} (install them, or unset OPENMVS_NO_APT)"
    fi
    sudo=()
    if [[ "$(id -u)" != 0 ]]; then
        command -v sudo >/dev/null || die "missing build packages (${missing[*]}) and no sudo: run 'apt-get install -y ${missing[*]}' as root"
        sudo=(sudo)
    fi
    say "installing build packages: ${missing[*]}"
    "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get update -qq \
        || die "apt-get update failed"
    "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        "${missing[@]}" >/dev/null || die "apt-get install ${missing[*]} failed"
elif ! command -v dpkg-query >/dev/null; then
    say "not a Debian system: make sure these (or their equivalents) are installed: ${APT_PACKAGES[*]}"
fi
for t in cmake make g++ tar sha256sum; do
    command -v "$t" >/dev/null || die "'$t' not found on PATH"
done

# --- sources ---------------------------------------------------------------------------
tmp="$(mktemp -d "$root/.build-$VERSION.XXXXXX")"
cleanup() { rm -rf "$tmp"; }
trap cleanup EXIT
mkdir -p "$tmp/archives" "$tmp/src" "$tmp/build" "$tmp/out/bin" "$tmp/smoke"

fetch() {  # fetch NAME SHA256
    local name=$1 want=$2 file="$tmp/archives/$1" got
    if [[ "$source_arg" =~ ^https?:// ]]; then
        say "downloading ${source_arg%/}/$name"
        if command -v curl >/dev/null; then
            curl -fsSL --retry 3 -o "$file" "${source_arg%/}/$name" || die "download of ${source_arg%/}/$name failed"
        else
            wget -q -O "$file" "${source_arg%/}/$name" || die "download of ${source_arg%/}/$name failed"
        fi
    else
        [[ -f "$source_arg/$name" ]] || die "$source_arg/$name not found (give a folder or URL holding $OPENMVS_ARCHIVE and $VCG_ARCHIVE)"
        cp "$source_arg/$name" "$file"
    fi
    got="$(sha256sum "$file" | cut -d' ' -f1)"
    if [[ "$got" != "$want" ]]; then
        [[ "${OPENMVS_ANY_ARCHIVE:-0}" == 1 ]] || die "$name has sha256 $got, expected $want (set OPENMVS_ANY_ARCHIVE=1 to build it anyway)"
        say "warning: $name has sha256 $got, not the vendored $want"
    fi
    echo "$got"
}
openmvs_sha="$(fetch "$OPENMVS_ARCHIVE" "$OPENMVS_SHA256")"
vcg_sha="$(fetch "$VCG_ARCHIVE" "$VCG_SHA256")"
tar -xzf "$tmp/archives/$OPENMVS_ARCHIVE" -C "$tmp/src" || die "cannot unpack $OPENMVS_ARCHIVE"
tar -xzf "$tmp/archives/$VCG_ARCHIVE" -C "$tmp/src" || die "cannot unpack $VCG_ARCHIVE"
src="$tmp/src/openMVS-$VERSION"
vcg="$tmp/src/vcglib"
[[ -f "$src/CMakeLists.txt" ]] || die "$OPENMVS_ARCHIVE does not unpack to openMVS-$VERSION/"
[[ -f "$vcg/vcg/complex/complex.h" ]] || die "$VCG_ARCHIVE does not unpack to vcglib/ with vcg/complex/complex.h"

# --- build -----------------------------------------------------------------------------
jobs="${OPENMVS_JOBS:-$(nproc)}"
start=$(date +%s)
: >"$log"
say "building OpenMVS $VERSION with $jobs jobs (12-25 min on 2 cores); log: $log"
cmake -S "$src" -B "$tmp/build" -DVCG_ROOT="$vcg" "${CMAKE_OPTIONS[@]}" >>"$log" 2>&1 \
    || { tail -n 25 "$log" >&2; die "cmake failed; see $log"; }
make -C "$tmp/build" -j"$jobs" "${TOOLS[@]}" >>"$log" 2>&1 \
    || { grep -m 5 -E "error|Error" "$log" >&2 || true; die "make failed; see $log"; }

for t in "${TOOLS[@]}"; do
    f="$(find "$tmp/build" -type f -name "$t" -perm -u+x | head -n 1)"
    [[ -n "$f" ]] || die "make finished but $t was not built; see $log"
    cp "$f" "$tmp/out/bin/$t"
    # each program must load its libraries and report the version (it writes a log file
    # into its working folder, hence the scratch folder)
    (cd "$tmp/smoke" && "$tmp/out/bin/$t" --help >"$tmp/smoke/$t.txt" 2>&1) || true
    if ldd "$tmp/out/bin/$t" 2>/dev/null | grep -q "not found"; then
        ldd "$tmp/out/bin/$t" | grep "not found" >&2
        die "$t was built but cannot load its libraries"
    fi
    grep -qs "OpenMVS.*v$VERSION" "$tmp/smoke/"* \
        || die "$t was built but does not start: $(head -n 3 "$tmp/smoke/$t.txt" | tr '\n' ' ')"
done
seconds=$(($(date +%s) - start))

cp "$src/LICENSE" "$tmp/out/LICENSE"
{
    echo "key: $key"
    echo "openmvs: $VERSION ($OPENMVS_ARCHIVE sha256 $openmvs_sha)"
    echo "vcglib: $VCG_ARCHIVE sha256 $vcg_sha"
    echo "cmake: ${CMAKE_OPTIONS[*]}"
    echo "compiler: $(g++ --version | head -n 1)"
    echo "built: $(date -u +%Y-%m-%dT%H:%M:%SZ) on $(uname -srm) in ${seconds} s with make -j$jobs"
    echo "source: $source_arg"
} >"$tmp/out/STAMP"

# --- move into place -------------------------------------------------------------------
if [[ -e "$dest" ]]; then
    mv "$dest" "$tmp/previous"
fi
mv "$tmp/out" "$dest"
cp "$log" "$dest/build.log"
say "built OpenMVS $VERSION in ${seconds} s: ${TOOLS[*]}"
echo "$dest/bin"
