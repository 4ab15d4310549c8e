# hivbdm: `make demo` and `make test` work on a fresh machine (they run `setup` first).
# docs/install.md explains setup as root or not, PYTHON=, constraints.txt, `make lock` and
# what to do about each line these targets can stop with.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
# every package `make setup` installs, pinned; rewritten by `make lock`
CONSTRAINTS := constraints.txt
# the gige plugin's system packages: Aravis itself, and what pygobject and pycairo (built
# from source by pip) compile against; tools/gige_missing.sh also asks for pythonX.Y-dev
# when PYTHON has no Python.h
APT_PACKAGES := gir1.2-aravis-0.8 aravis-tools-cli libgirepository1.0-dev libcairo2-dev pkg-config
STAMP := $(VENV)/.hivbdm-installed
LOCK_DIR ?= /tmp
export PREFECT_SERVER_ANALYTICS_ENABLED := false
export PREFECT_LOGGING_LEVEL ?= WARNING
# `make test` runs the suite on this many pytest-xdist workers (camera tests on one of them)
TEST_WORKERS ?= 2

.PHONY: setup lock demo test bench lint clean FORCE

# tools/check_python.sh prints one line if $(1) cannot build the venv (missing, older than
# requires-python, no venv/ensurepip); the recipes raise it with $(error), so that line is
# all `make` prints. Once the venv exists it is its own Python that is checked.
python_problem = $(shell sh tools/check_python.sh $(1))
VENV_HINT := $(if $(wildcard $(PY)), (that is $(VENV)'s Python: rm -rf $(VENV) first))
SETUP_PYTHON := $(if $(wildcard $(PY)),$(PY),$(PYTHON))

# A venv set up without the gige extra records the apt packages it lacked in the stamp
# ("gige-missing: ..."); once that list changes (someone installed them) the stamp is stale.
GIGE_RECORDED := $(shell sed -n 's/^gige-missing: //p' $(STAMP) 2>/dev/null)
ifneq ($(strip $(GIGE_RECORDED)),)
ifneq ($(sort $(shell sh tools/gige_missing.sh $(PY) $(APT_PACKAGES))),$(sort $(GIGE_RECORDED)))
STAMP_RECHECK := FORCE
endif
endif

setup: $(STAMP)
	@sed -n 's/^gige-missing: \(..*\)/gige plugin not installed (everything else is): it needs the apt packages \1 (as root: apt-get install \1; then make setup)/p' $(STAMP)

# Root with apt-get installs the gige packages; anyone else (or a failed apt-get) gets every
# extra but gige and the one line above. pip always installs with -c $(CONSTRAINTS).
$(STAMP): pyproject.toml $(CONSTRAINTS) $(STAMP_RECHECK)
	$(eval PYTHON_PROBLEM := $(call python_problem,$(SETUP_PYTHON)))$(if $(PYTHON_PROBLEM),$(error $(PYTHON_PROBLEM)$(VENV_HINT)))
	@missing=$$(sh tools/gige_missing.sh $(SETUP_PYTHON) $(APT_PACKAGES)); \
	if [ -n "$$missing" ] && [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "apt-get: installing $$missing (for the gige plugin)"; \
	  DEBIAN_FRONTEND=noninteractive apt-get install -y -q $$missing >/dev/null 2>&1 || \
	  { apt-get update -q >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q $$missing >/dev/null 2>&1; } || \
	  echo "apt-get install $$missing failed: setting up without the gige plugin"; \
	fi
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q -c $(CONSTRAINTS) --upgrade pip
	@missing=$$(sh tools/gige_missing.sh $(PY) $(APT_PACKAGES)); \
	if [ -z "$$missing" ]; then extras=all; else extras=$$($(PY) tools/extras.py gige) || exit 1; fi; \
	echo "$(PIP) install -q -c $(CONSTRAINTS) -e '.[$$extras]'"; \
	$(PIP) install -q -c $(CONSTRAINTS) -e ".[$$extras]" && \
	printf 'extras: %s\ngige-missing: %s\n' "$$extras" "$$missing" > $(STAMP)

# Re-resolve pyproject.toml's [all] (gige included, so its apt packages must be there) in
# throw-away venvs under $(LOCK_DIR) and write every resolved version to $(CONSTRAINTS):
# with $(PYTHON), then with each other LOCK_PYTHONS (the system python3 a non-root user
# gets) for the packages only it needs (tools/lock.sh).
LOCK_PYTHONS ?= $(PYTHON) $(wildcard /usr/bin/python3)
lock:
	$(eval PYTHON_PROBLEM := $(call python_problem,$(PYTHON)))$(if $(PYTHON_PROBLEM),$(error $(PYTHON_PROBLEM)))
	$(eval LOCK_MISSING := $(shell sh tools/gige_missing.sh $(PYTHON) $(APT_PACKAGES)))$(if $(LOCK_MISSING),$(error make lock pins the gige extra too, so it needs the apt packages $(LOCK_MISSING) (as root: apt-get install $(LOCK_MISSING))))
	@LOCK_DIR=$(LOCK_DIR) APT_PACKAGES="$(APT_PACKAGES)" sh tools/lock.sh $(CONSTRAINTS) $(PYTHON) $(filter-out $(PYTHON),$(LOCK_PYTHONS))

demo: setup
	$(VENV)/bin/hivbdm demo --out out/demo

# test and lint check the import contracts of pyproject.toml (docs/architecture.md) first:
# a broken layer fails in seconds, before the suite.
test: setup
	$(VENV)/bin/lint-imports --no-cache
	$(VENV)/bin/pytest -q -n $(TEST_WORKERS) --dist loadgroup -m 'not realtime'
	@# the realtime tests time-stamp live serial and camera streams: let the parallel phase's
	@# servers and workers wind down first (1-min load average below 1.5, at most 60 s)
	@for i in $$(seq 60); do awk '{exit !($$1 < 1.5)}' /proc/loadavg 2>/dev/null && break; sleep 1; done
	$(VENV)/bin/pytest -q -n 0 -m realtime

bench: setup
	$(PY) benchmarks/run_all.py $(BENCH_ARGS)

lint: setup
	$(VENV)/bin/ruff check pipeline plugins stores tests benchmarks tools
	$(VENV)/bin/lint-imports --no-cache

clean:
	rm -rf out .pytest_cache
