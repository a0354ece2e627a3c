#!/usr/bin/env bash
# Offscreen MuJoCo rendering (MUJOCO_GL=egl) needs Mesa's EGL. Install it from Debian's packages when it is
# missing and we may (root with apt-get); otherwise say what is needed. Nothing fails here; without EGL the
# render tests skip (a failure under CI=true) and --render says it cannot render here.
set -u
source "$(dirname "$0")/apt-install.sh"
if ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1'; then
  exit 0
fi
apt_install libegl1 libgl1-mesa-dri
case $? in
  0) ;;
  1) echo "could not install libegl1; --render will not work (install libegl1 libgl1-mesa-dri)" ;;
  *) echo "note: libEGL not found; --render needs Debian's libegl1 and libgl1-mesa-dri" ;;
esac
exit 0
