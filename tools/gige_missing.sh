#!/bin/sh
# tools/gige_missing.sh PYTHON PACKAGE...
# Prints, on one line, the apt packages the gige plugin needs that are not installed (nothing
# if all are): the PACKAGEs dpkg does not report as installed, and pythonX.Y-dev if PYTHON has
# no Python.h (pygobject and pycairo are built from source against it). Without dpkg (not a
# Debian/Ubuntu machine) the PACKAGEs count as missing unless pkg-config finds
# gobject-introspection-1.0 and cairo. Used by `make setup`, which installs every extra but
# gige when this prints something and apt-get cannot install them (not root, or apt fails).
py="$1"
shift
missing=""
if command -v dpkg-query >/dev/null 2>&1; then
  for p in "$@"; do
    dpkg-query -W -f='${Status}\n' "$p" 2>/dev/null | grep -q 'install ok installed' || missing="$missing $p"
  done
elif ! pkg-config --exists gobject-introspection-1.0 cairo 2>/dev/null; then
  missing=" $*"
fi
if ! "$py" -c 'import os, sys, sysconfig; sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))' >/dev/null 2>&1; then
  dev=$("$py" -c 'import sys; print("python%d.%d-dev" % sys.version_info[:2])' 2>/dev/null)
  missing="$missing ${dev:-python3-dev}"
fi
echo "${missing# }"
