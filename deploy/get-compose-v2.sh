#!/bin/bash
# Compose v2 where Debian 12 has only v1: Debian 13's docker-compose package (Compose v2, one Go
# binary that needs only libc >= 2.34) fetched by apt from the machine's Debian mirror and unpacked
# into a directory of this checkout. Nothing of the system changes: its apt sources, lists, cache
# and installed packages stay as they were.
#
#   deploy/get-compose-v2.sh [DIR]       # DIR: default build/compose-v2
#   DOCKER_CONFIG=DIR/docker docker compose version
#
# DIR/docker is a Docker client config directory whose cli-plugins/ holds the binary, so
# `docker compose` finds it when DOCKER_CONFIG names that directory; DIR/bin/docker-compose is the
# same binary to run on its own. A second run reuses what the first fetched.
#
# Trust is apt's own chain: the suite's InRelease must be signed by a key of Debian's archive
# keyring (debian-archive-keyring, which in Debian 12 holds the Debian 13 keys), the Packages index
# must match the hash that InRelease gives, and the .deb the hash and size that Packages gives.
# Any failure (a bad signature, a missing file, no network) stops here with exit 1.
# MIRROR (default http://deb.debian.org/debian) and SUITE (default trixie) choose where from,
# KEYRING (default Debian's archive keyring) the keys its InRelease must be signed with.
set -euo pipefail
cd "$(dirname "$0")/.."
DIR=${1:-build/compose-v2}
MIRROR=${MIRROR:-http://deb.debian.org/debian}
SUITE=${SUITE:-trixie}
KEYRING=${KEYRING:-/usr/share/keyrings/debian-archive-keyring.gpg}
plugin=$DIR/docker/cli-plugins/docker-compose

say() { echo "get-compose-v2: $*"; }
die() { echo "get-compose-v2: $*" >&2; exit 1; }

if [ -x "$plugin" ] && "$plugin" version --short 2>/dev/null | grep -q '^2\.'; then
  say "Compose $("$plugin" version --short) already in $DIR"
  exit 0
fi
command -v apt-get >/dev/null || die "needs apt-get (Debian or a derivative)"
[ -r "$KEYRING" ] || die "no $KEYRING (apt-get install debian-archive-keyring)"

t0=$SECONDS
DIR=$(mkdir -p "$DIR" && cd "$DIR" && pwd)
apt_dir=$DIR/apt
rm -rf "$apt_dir" "$DIR/root"
mkdir -p "$apt_dir/lists/partial" "$apt_dir/cache/archives/partial" "$apt_dir/sources.list.d" "$apt_dir/download"
echo "deb [signed-by=$KEYRING] $MIRROR $SUITE main" >"$apt_dir/sources.list"
: >"$apt_dir/status"
# Every path apt writes or reads its package state from is ours: a one-off sources list (and no
# sources.list.d), our own lists and cache, and an empty dpkg status (so nothing installed here
# decides which version is taken). --error-on=any: a failed fetch or signature is an error, not a
# warning. No translations: only the package index is needed.
apt=(apt-get -q
     -o "Dir::Etc::SourceList=$apt_dir/sources.list" -o "Dir::Etc::SourceParts=$apt_dir/sources.list.d"
     -o "Dir::State::Lists=$apt_dir/lists" -o "Dir::Cache=$apt_dir/cache" -o "Dir::State::status=$apt_dir/status"
     -o "Acquire::Languages=none")
"${apt[@]}" --error-on=any update >"$apt_dir/update.log" 2>&1 \
  || die "apt-get update of $SUITE failed: $(grep -m1 -E '^(E|W):' "$apt_dir/update.log" || tail -n1 "$apt_dir/update.log")"
# apt's sandbox user must be able to write where the .deb goes.
if id _apt >/dev/null 2>&1; then chown _apt "$apt_dir/download"; fi
(cd "$apt_dir/download" && "${apt[@]}" download docker-compose >"$apt_dir/download.log" 2>&1) \
  || die "apt-get download docker-compose failed: $(grep -m1 -E '^(E|W):' "$apt_dir/download.log" || tail -n1 "$apt_dir/download.log")"
deb=$(ls "$apt_dir"/download/docker-compose_*.deb)

# apt-get download has checked the hash already; say which it was, from the signed index.
want=$("${apt[@]/apt-get/apt-cache}" show docker-compose | awk '/^SHA256:/ {print $2; exit}')
got=$(sha256sum "$deb" | cut -d' ' -f1)
[ "$want" = "$got" ] || die "$(basename "$deb"): SHA256 $got, the signed index says $want"

dpkg-deb -x "$deb" "$DIR/root"
bin=$DIR/root/usr/libexec/docker/cli-plugins/docker-compose
[ -x "$bin" ] || die "$(basename "$deb") has no usr/libexec/docker/cli-plugins/docker-compose"
version=$("$bin" version --short 2>&1) || die "the binary does not run here: $version"
case "$version" in 2.*) ;; *) die "$(basename "$deb") is Compose $version, not v2" ;; esac
mkdir -p "$DIR/docker/cli-plugins" "$DIR/bin"
ln -sfn "$bin" "$plugin"
ln -sfn "$bin" "$DIR/bin/docker-compose"
rm -rf "$apt_dir/lists" "$apt_dir/cache"
say "Compose $version from $SUITE ($(basename "$deb"), SHA256 $got) in $DIR, $((SECONDS - t0)) s"
say "use: DOCKER_CONFIG=$DIR/docker docker compose ...   or   $DIR/bin/docker-compose ..."
