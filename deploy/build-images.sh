#!/bin/sh
# Builds the cluster's images with no image registry: vpr (every tier), vpr-redis and vpr-prometheus.
#   deploy/build-images.sh [TAG]        (TAG defaults to the project's version, 0.1.0)
# - The base is Debian bookworm from debootstrap (minbase), brought in with `docker import`.
# - Python's packages are `pip download .` into deploy/wheels; the build installs from there alone.
# - Redis and Prometheus are Debian's packages on the same base.
# The base root filesystem and the wheels are cached under VPR_IMAGE_CACHE (default ~/.cache/vpr/images),
# each under a hash of what makes it (the debootstrap recipe; the requirements), so a second run redoes only
# what changed; Docker's layer cache does the rest. Needs root (debootstrap) and a running dockerd.
set -eu
cd "$(dirname "$0")/.."
tag=${1:-0.1.0}
cache=${VPR_IMAGE_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/vpr/images}
mirror=${VPR_DEBIAN_MIRROR:-http://deb.debian.org/debian}
suite=bookworm
mkdir -p "$cache"

say() { echo "build-images: $*" >&2; }
digest() { sha256sum | cut -c1-16; }

# ---- the base: debootstrap, once per recipe ----
recipe="debootstrap --variant=minbase $suite $mirror; policy-rc.d 101; no docs"
base_key=$(printf '%s' "$recipe" | digest)
base=vpr-base:$base_key
if ! docker image inspect "$base" >/dev/null 2>&1; then
  tarball=$cache/base-$base_key.tar
  if [ ! -f "$tarball" ]; then
    say "debootstrap $suite (minbase) from $mirror"
    root=$cache/rootfs-$base_key.partial
    rm -rf "$root"
    debootstrap --variant=minbase "$suite" "$root" "$mirror" >"$cache/debootstrap.log" 2>&1 \
      || { tail -n 20 "$cache/debootstrap.log" >&2; exit 1; }
    # As Debian's own container images do: packages never start services in a build, and skip their docs.
    printf '#!/bin/sh\nexit 101\n' >"$root/usr/sbin/policy-rc.d"
    chmod +x "$root/usr/sbin/policy-rc.d"
    printf 'path-exclude /usr/share/doc/*\npath-exclude /usr/share/man/*\npath-exclude /usr/share/locale/*\n' \
      >"$root/etc/dpkg/dpkg.cfg.d/excludes"
    rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
    tar -C "$root" --numeric-owner -cf "$tarball.partial" .
    mv "$tarball.partial" "$tarball"
    rm -rf "$root"
  fi
  say "docker import $base"
  docker import "$tarball" "$base" >/dev/null
fi

# ---- the wheels: pip download, once per list of requirements and base ----
# Two passes. This machine's pip takes what its own configuration offers (here: the CPU build of torch on
# disk). Then the image's own Python (bookworm's 3.11.2) fills in what its markers add, such as
# `python_full_version < "3.11.3"`: pip's --python-version does not evaluate markers for the target.
docker build --quiet --network host --build-arg "BASE=$base" --target python -t "vpr-python:$tag" - \
  <deploy/Dockerfile >/dev/null  # the python stage copies nothing in: no build context to send
wheels_key=$( (python3 deploy/requirements.py; echo "$base") | digest)
wheels=$cache/wheels-$wheels_key
if [ ! -d "$wheels" ]; then
  say "pip download the project's requirements into $wheels"
  rm -rf "$wheels.partial"
  mkdir -p "$wheels.partial"
  python3 deploy/requirements.py >"$wheels.partial/requirements.txt"
  python3 -m pip download --quiet --dest "$wheels.partial" -r "$wheels.partial/requirements.txt" \
    2>"$cache/pip-download.log" || { tail -n 20 "$cache/pip-download.log" >&2; exit 1; }
  # A TLS-inspecting proxy's CA (this machine's pip `cert`) goes in with it, read-only.
  cert=${PIP_CERT:-$(python3 -m pip config list 2>/dev/null | sed -n "s/^global\.cert='\(.*\)'\$/\1/p")}
  set -- -v "$wheels.partial:/wheels"
  if [ -n "$cert" ] && [ -f "$cert" ]; then set -- "$@" -v "$cert:/etc/vpr-pip-ca.crt:ro" -e PIP_CERT=/etc/vpr-pip-ca.crt; fi
  docker run --rm --network host -e PIP_RETRIES=1 "$@" "vpr-python:$tag" sh -c \
    'python3 -m venv /tmp/venv && /tmp/venv/bin/pip download --quiet --find-links /wheels --dest /wheels \
     -r /wheels/requirements.txt' 2>>"$cache/pip-download.log" || { tail -n 20 "$cache/pip-download.log" >&2; exit 1; }
  mv "$wheels.partial" "$wheels"
fi
find deploy/wheels -mindepth 1 ! -name .gitignore -delete
cp -l "$wheels"/* deploy/wheels/ 2>/dev/null || cp "$wheels"/* deploy/wheels/

# ---- the images ----
say "docker build vpr:$tag (deploy/Dockerfile)"
docker build --quiet --network host --build-arg "BASE=$base" --build-arg PIP_ARGS=--no-index -t "vpr:$tag" \
  -f deploy/Dockerfile . >/dev/null
for image in redis prometheus; do  # these copy nothing in either
  say "docker build vpr-$image:$tag (deploy/$image.Dockerfile)"
  docker build --quiet --network host --build-arg "BASE=$base" -t "vpr-$image:$tag" - <"deploy/$image.Dockerfile" >/dev/null
done
say "built vpr:$tag, vpr-redis:$tag and vpr-prometheus:$tag on $base"
