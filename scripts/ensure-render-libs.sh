#!/usr/bin/env bash
# Offscreen MuJoCo rendering (MUJOCO_GL=egl) needs Mesa's EGL. Install it from Debian's packages when it is
# missing and we may (root with apt); otherwise say what is needed. Rendering is optional: nothing fails here.
set -u
if ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1'; then
  exit 0
fi
if [[ $(id -u) -eq 0 ]] && command -v apt-get >/dev/null 2>&1; then
  echo "installing Mesa EGL for offscreen rendering (libegl1 libgl1-mesa-dri)"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q libegl1 libgl1-mesa-dri >/dev/null 2>&1 \
    || echo "could not install libegl1; --render will not work (install libegl1 libgl1-mesa-dri)"
else
  echo "note: libEGL not found; --render needs Debian's libegl1 and libgl1-mesa-dri"
fi
exit 0
