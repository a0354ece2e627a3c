#!/usr/bin/env bash
# The operator console (GET / of the input station) draws the local model with three.js, which the station
# serves itself (no CDN at run time). This installs it from the npm registry into
# input_station/console/node_modules with `npm ci` against the committed package-lock.json, when it is
# missing or not the locked version. Node.js and npm come from Debian's packages when they are missing and
# we may install them (root with apt-get). Exit status 1 if three.js could not be installed: the console
# cannot work without it, and its browser test must not skip.
set -u
source "$(dirname "$0")/apt-install.sh"
here="$(cd "$(dirname "$0")/.." && pwd)"
dir="$here/input_station/console"
want="$(sed -n 's/.*"three": *"\([^"]*\)".*/\1/p' "$dir/package.json" | head -1)"
have() {
  [[ -f "$dir/node_modules/three/package.json" ]] \
    && grep -q "\"version\": *\"$want\"" "$dir/node_modules/three/package.json" \
    && [[ -f "$dir/node_modules/three/build/three.module.js" ]]
}
if have; then
  exit 0
fi
if ! command -v npm >/dev/null 2>&1; then
  apt_install nodejs npm || true
fi
if ! command -v npm >/dev/null 2>&1; then
  echo "error: npm is needed to install three.js for the operator console (apt-get install nodejs npm)" >&2
  exit 1
fi
echo "installing three.js $want for the operator console (npm ci in input_station/console)" >&2
(cd "$dir" && npm ci --no-audit --no-fund --loglevel=error >/dev/null) || true
if have; then
  exit 0
fi
echo "error: could not install three.js $want (npm ci in $dir failed)" >&2
exit 1
