#!/bin/sh
# tools/lock.sh OUT PYTHON [PYTHON...]   (run by `make lock`; docs/install.md)
# Resolves pyproject.toml's [all] extras from scratch with the first PYTHON in a throw-away
# venv (under $LOCK_DIR, default /tmp) and writes `pip freeze --all --exclude-editable` to
# OUT. Each further PYTHON (another interpreter on the machine, e.g. the system python3 a
# non-root user gets) then installs [all] under those pins, and what only it needs (a
# backport behind a python_full_version marker, say) is added, so that OUT pins every
# package `make setup` installs with any of them. A further PYTHON that cannot build hivbdm
# with the gige extra is skipped, with a line saying why.
set -e
out="$1"
shift
here=$(cd "$(dirname "$0")" && pwd)
repo=$(dirname "$here")
apt_packages=${APT_PACKAGES:-}
tmp=$(mktemp -d "${LOCK_DIR:-/tmp}/hivbdm-lock.XXXXXX")
trap 'rm -rf "$tmp"' EXIT
: > "$tmp/pins"
seen=""
n=0
resolved=""
for py in "$@"; do
  real=$("$py" -c 'import os, sys; print(os.path.realpath(sys.executable))' 2>/dev/null) || real="$py"
  case " $seen " in *" $real "*) continue ;; esac
  seen="$seen $real"
  if [ "$n" -gt 0 ]; then       # the first PYTHON was checked by the Makefile
    problem=$(sh "$here/check_python.sh" "$py") || { echo "make lock: skipping $py: $problem"; continue; }
    # shellcheck disable=SC2086
    missing=$(sh "$here/gige_missing.sh" "$py" $apt_packages)
    if [ -n "$missing" ]; then echo "make lock: skipping $py: gige needs $missing"; continue; fi
  fi
  n=$((n + 1))
  venv="$tmp/venv$n"
  if [ "$n" = 1 ]; then pins=""; else pins="-c $tmp/pins"; fi
  echo "make lock: resolving pyproject.toml [all] with $py in a fresh venv ($venv)${pins:+, under the pins so far}"
  "$py" -m venv "$venv"
  # shellcheck disable=SC2086
  "$venv/bin/pip" install -q $pins --upgrade pip
  # shellcheck disable=SC2086
  (cd "$repo" && "$venv/bin/pip" install -q $pins -e '.[all]')
  "$venv/bin/pip" freeze --all --exclude-editable | grep -iv '^hivbdm[ =@]' > "$tmp/freeze"
  # under the pins so far a shared package has the pinned version: the union adds only
  # what this Python needs besides
  LC_ALL=C sort -f -u -t = -k 1,1 "$tmp/pins" "$tmp/freeze" > "$tmp/union"
  mv "$tmp/union" "$tmp/pins"
  which=$("$venv/bin/python" -c 'import platform as p; print("Python", p.python_version(), "on", p.system(), p.machine())')
  resolved="${resolved:+$resolved, then }$which"
  rm -rf "$venv"
done
{
  echo "# Every package \`make setup\` installs, at the version it installs (pip install -c)."
  echo "# Written by \`make lock\`: pip install -e '.[all]' in a fresh venv, then"
  echo "# pip freeze --all --exclude-editable; resolved with $resolved."
  echo "# Do not edit by hand: change pyproject.toml, run \`make lock\`, commit both."
  cat "$tmp/pins"
} > "$out.new"
mv "$out.new" "$out"
echo "make lock: wrote $out, $(grep -c '==' "$out") pins (git diff $out to review)"
