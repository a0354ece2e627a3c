#!/usr/bin/env bash
# The two-host test (tests/test_two_hosts.py) puts each site in its own network namespace with iproute2's
# `ip` (and reads sockets with its `ss`). Install Debian's iproute2 when it is missing and we may (root
# with apt-get); otherwise say what is needed and exit 0: the test then skips with that message. Without
# root the test skips anyway (namespaces need it), so nothing is installed then.
set -u
source "$(dirname "$0")/apt-install.sh"
have() { command -v "$1" >/dev/null 2>&1 || [[ -x /usr/sbin/$1 || -x /sbin/$1 ]]; }
if have ip && have ss; then
  exit 0
fi
[[ $(id -u) -eq 0 ]] || exit 0
apt_install iproute2
case $? in
  0) ;;
  1) echo "could not install iproute2; the two-host test will skip (apt-get install iproute2)" >&2 ;;
  *) echo "note: ip/ss not found; the two-host test needs iproute2" >&2 ;;
esac
exit 0
