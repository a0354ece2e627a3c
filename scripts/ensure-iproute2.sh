#!/usr/bin/env bash
# The two-host test (tests/test_two_hosts.py) puts each site in its own network namespace with iproute2's
# `ip` (and reads sockets with its `ss`). Install Debian's iproute2 when it is missing and we may (root
# with apt-get); otherwise say what is needed and exit 0: the test then skips with that message. Without
# root the test skips anyway (namespaces need it), so nothing is installed then.
set -u
have() { command -v "$1" >/dev/null 2>&1 || [[ -x /usr/sbin/$1 || -x /sbin/$1 ]]; }
if have ip && have ss; then
  exit 0
fi
if [[ $(id -u) -eq 0 ]] && command -v apt-get >/dev/null 2>&1; then
  echo "installing Debian's iproute2 for the two-host test" >&2
  export DEBIAN_FRONTEND=noninteractive
  if ! apt-get install -y -q --no-install-recommends iproute2 >/dev/null 2>&1; then
    apt-get update -q >/dev/null 2>&1 || true
    apt-get install -y -q --no-install-recommends iproute2 >/dev/null 2>&1 \
      || echo "could not install iproute2; the two-host test will skip (apt-get install iproute2)" >&2
  fi
elif [[ $(id -u) -eq 0 ]]; then
  echo "note: ip/ss not found; the two-host test needs iproute2" >&2
fi
exit 0
