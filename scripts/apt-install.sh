#!/usr/bin/env bash
# Sourced by scripts/ensure-*.sh: install Debian packages when we may (root with apt-get). A fresh machine
# or container often has no package lists yet, so a failed install is tried once more after
# `apt-get update`.
#   apt_install PACKAGE...   returns 0 when installed, 1 when apt-get failed twice, 2 when we may not
#                            (not root, or no apt-get): the caller then says what is needed.
apt_install() {
  if [[ $(id -u) -ne 0 ]] || ! command -v apt-get >/dev/null 2>&1; then
    return 2
  fi
  echo "installing Debian's $* (apt-get)" >&2
  export DEBIAN_FRONTEND=noninteractive
  if apt-get install -y -q --no-install-recommends "$@" >/dev/null 2>&1; then
    return 0
  fi
  apt-get update -q >/dev/null 2>&1 || true
  apt-get install -y -q --no-install-recommends "$@" >/dev/null 2>&1
}
