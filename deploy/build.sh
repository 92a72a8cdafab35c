#!/usr/bin/env bash
# Build the dpn-reward image (docs/deploy.md, "Building the image").
#
#   deploy/build.sh                 production: the official python base, PyPI and the torch index
#   deploy/build.sh --offline       no image registry: a Debian base made here with debootstrap and
#                                   `docker import`, Python packages from deploy/wheelhouse, which this
#                                   script fills on the host first (`pip wheel`), so the build itself
#                                   needs no network
#
# Options:
#   --tag TAG          image to build (default dpn-reward:latest)
#   --base-tag TAG     the offline base (default dpn-base:bookworm; made once, then reused)
#   --rebuild-base     make the offline base again even if it exists
#   --base-only        stop after the offline base
#   --mirror URL       Debian mirror for debootstrap (default http://deb.debian.org/debian)
#
# The host's pip settings (index, certificates, find-links) are used on the host only: the image
# installs with --no-index from the wheelhouse and keeps no pip configuration.
set -euo pipefail
cd "$(dirname "$0")/.."

tag=dpn-reward:latest
base_tag=dpn-base:bookworm
offline=0
rebuild_base=0
base_only=0
mirror=http://deb.debian.org/debian
torch_version=$(sed -n 's/^ARG TORCH_VERSION=//p' Dockerfile)
while [ $# -gt 0 ]; do
  case "$1" in
    --offline) offline=1 ;;
    --tag) tag=$2; shift ;;
    --base-tag) base_tag=$2; shift ;;
    --rebuild-base) rebuild_base=1 ;;
    --base-only) offline=1; base_only=1 ;;
    --mirror) mirror=$2; shift ;;
    -h | --help) sed -n '2,19p' "$0"; exit 0 ;;
    *) echo "deploy/build.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done

say() { printf '[build %s] %s\n' "$(date +%H:%M:%S)" "$*"; }

if [ "$offline" = 0 ]; then
  say "production build of $tag (official base, PyPI and the torch CPU index)"
  exec docker build -t "$tag" .
fi

# What the image needs from Debian: Python with venv, and EGL + Mesa for headless MuJoCo rendering.
# The Dockerfile installs the same list with apt-get when a base lacks it.
packages=$(sed -n 's/^ARG RUNTIME_PACKAGES="\(.*\)"/\1/p' Dockerfile)

make_base() {
  command -v debootstrap >/dev/null || { echo "deploy/build.sh: debootstrap is missing (apt-get install -y debootstrap)" >&2; exit 1; }
  local rootfs
  rootfs=$(mktemp -d /var/tmp/dpn-base.XXXXXX)
  trap 'rm -rf "$rootfs"' EXIT
  say "debootstrap bookworm (minbase + ${packages// /,}) into $rootfs"
  debootstrap --variant=minbase --include="${packages// /,}" bookworm "$rootfs" "$mirror" >"$rootfs.log" 2>&1 \
    || { tail -20 "$rootfs.log" >&2; exit 1; }
  rm -f "$rootfs.log"
  # An image is what a container needs, not a bootable system: no apt lists, caches or docs.
  rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/*.bin "$rootfs"/var/cache/apt/archives/*.deb \
    "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/locale/*
  say "docker import as $base_tag"
  tar -C "$rootfs" --numeric-owner -c . | docker import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin LANG=C.UTF-8' \
    --change 'CMD ["/bin/bash"]' - "$base_tag" >/dev/null
  rm -rf "$rootfs"
  trap - EXIT
}

start=$(date +%s)
if [ "$rebuild_base" = 1 ] || ! docker image inspect "$base_tag" >/dev/null 2>&1; then
  make_base
else
  say "base $base_tag exists (--rebuild-base makes it again)"
fi
[ "$base_only" = 1 ] && { say "base ready in $(($(date +%s) - start)) s"; exit 0; }

# Wheels for the base's Python (Debian bookworm: CPython 3.11, glibc 2.36, the host's architecture).
python=${PYTHON:-python3}
want=$(docker run --rm "$base_tag" python3 -c 'import sys; print("%d.%d" % sys.version_info[:2])')
have=$("$python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
if [ "$want" != "$have" ]; then
  echo "deploy/build.sh: the base has Python $want, $python is $have: set PYTHON to a python$want" >&2
  exit 1
fi
# Filled again only when what it must hold changes (resolving alone takes minutes).
wanted=$("$python" -c "import tomllib; d = tomllib.load(open('pyproject.toml', 'rb')); print('\n'.join(['torch==$torch_version'] + d['project']['dependencies'] + d['project']['optional-dependencies']['onnx'] + d['build-system']['requires']))")
if [ "$wanted" = "$(cat deploy/wheelhouse/requirements.txt 2>/dev/null)" ]; then
  say "wheelhouse up to date ($(ls deploy/wheelhouse/*.whl | wc -l) wheels for deploy/wheelhouse/requirements.txt)"
else
  say "wheelhouse: torch==$torch_version, the project's dependencies and setuptools (pip wheel on the host)"
  rm -f deploy/wheelhouse/requirements.txt
  echo "$wanted" >deploy/wheelhouse/requirements.in
  # pipefail: the pipeline fails when pip does; the filter only drops the host config's noise.
  if ! "$python" -m pip wheel --quiet --wheel-dir deploy/wheelhouse -r deploy/wheelhouse/requirements.in 2>&1 \
    | { grep -v "^WARNING: Location '.*' is ignored" || true; }; then
    echo "deploy/build.sh: pip wheel failed" >&2
    exit 1
  fi
  mv deploy/wheelhouse/requirements.in deploy/wheelhouse/requirements.txt
fi

say "docker build -t $tag (base $base_tag, pip --no-index from the wheelhouse)"
docker build -t "$tag" --build-arg BASE_IMAGE="$base_tag" --build-arg PIP_OFFLINE=1 --network none .
say "built $tag in $(($(date +%s) - start)) s"
