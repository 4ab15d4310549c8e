#!/bin/sh
# tools/check_python.sh PYTHON
# Silent with exit 0 if PYTHON can build hivbdm's venv: it runs, it is at least the
# requires-python of pyproject.toml, and it has the venv and ensurepip modules (Debian and
# Ubuntu ship ensurepip separately, in pythonX.Y-venv). Otherwise it prints ONE line saying
# what is wrong and what to do, and exits 1. `make setup` and `make lock` run it before
# they create a venv; docs/install.md lists the lines.
py="${1:-python3}"
here=$(dirname "$0")
# requires-python = ">=3.11" in pyproject.toml (3.11 if it cannot be read)
min=$(sed -n 's/^requires-python *= *">= *\([0-9][0-9]*\.[0-9][0-9]*\)".*/\1/p' "$here/../pyproject.toml" 2>/dev/null)
[ -n "$min" ] || min=3.11
min_major=${min%%.*}
min_minor=${min#*.}

if ! command -v "$py" >/dev/null 2>&1; then
  echo "PYTHON=$py: no such command; install Python >= $min or pass PYTHON=/path/to/python$min"
  exit 1
fi
# the version as three numbers; a Python 2 runs this too
ver=$("$py" -c 'import sys; print("%d.%d.%d" % tuple(sys.version_info[:3]))' 2>/dev/null)
case "$ver" in
  [0-9]*.[0-9]*.[0-9]*) ;;
  *) echo "PYTHON=$py did not run as a Python; pass PYTHON=/path/to/python$min (or newer)"
     exit 1 ;;
esac
major=${ver%%.*}
rest=${ver#*.}
minor=${rest%%.*}
if [ "$major" -lt "$min_major" ] || { [ "$major" -eq "$min_major" ] && [ "$minor" -lt "$min_minor" ]; }; then
  echo "PYTHON=$py is Python $ver; hivbdm needs >= $min: pass PYTHON=/path/to/python$min (or newer)"
  exit 1
fi
if ! err=$("$py" -c 'import venv, ensurepip' 2>&1); then
  why=$(printf '%s\n' "$err" | tail -n 1)
  echo "PYTHON=$py (Python $ver) cannot make a venv ($why): install python$major.$minor-venv (apt) or pass another PYTHON="
  exit 1
fi
exit 0
