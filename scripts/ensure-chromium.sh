#!/usr/bin/env bash
# The browser tests (tests/test_console.py) drive Debian's Chromium headless over its DevTools protocol.
# Install it from Debian's packages when it is missing and we may (root with apt-get); otherwise say what
# is needed and exit 0: the browser tests then skip with that message (a failure under CI=true). Prints
# the browser's path if found.
set -u
source "$(dirname "$0")/apt-install.sh"
find_browser() {
  for b in "${MMT_CHROMIUM:-}" chromium chromium-browser google-chrome; do
    if [[ -n "$b" ]] && command -v "$b" >/dev/null 2>&1; then
      command -v "$b"
      return 0
    fi
  done
  return 1
}
if find_browser; then
  exit 0
fi
apt_install chromium fonts-dejavu-core
case $? in
  0) find_browser && exit 0 ;;
  1) echo "could not install chromium; the browser tests will skip (apt-get install chromium)" >&2 ;;
  *) echo "note: chromium not found; the browser tests need Debian's chromium package" >&2 ;;
esac
exit 0
