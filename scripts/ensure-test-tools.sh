#!/usr/bin/env bash
# Command line tools the tests call: openssl makes the certificates of the TLS tests (tests/test_security.py,
# tests/test_deploy.py, tests/test_two_hosts.py) and systemd-analyze verifies the shipped service units
# (tests/test_deploy.py). Install what is missing from Debian's packages when we may (root with apt-get);
# otherwise say what is needed and exit 0: those tests then skip (a failure under CI=true).
set -u
source "$(dirname "$0")/apt-install.sh"
missing=()
command -v openssl >/dev/null 2>&1 || missing+=(openssl)
command -v systemd-analyze >/dev/null 2>&1 || missing+=(systemd)
((${#missing[@]})) || exit 0
apt_install "${missing[@]}"
case $? in
  0) ;;
  1) echo "could not install ${missing[*]}; the tests that need them will skip (apt-get install ${missing[*]})" >&2 ;;
  *) echo "note: the TLS and service-unit tests need Debian's ${missing[*]}" >&2 ;;
esac
exit 0
