# Two entry points for a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-field lint venv clean bench

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,bench,fleet]'
	touch $(STAMP)

venv: $(STAMP)

# The whole system on emulated devices: the daemon, the modem emulator, a local MQTT broker
# and fleet server, an accelerated drive with a live status line, then the report PNG.
DEMO_ARGS ?=
demo: $(STAMP)
	$(BIN)/gyrogate demo $(DEMO_ARGS)

# The folders are mapped into the `gyrogate` namespace by package-dir, which the import
# graph of lint-imports and mypy cannot follow: they read a copy laid out as the installed
# namespace.
LAYERS := build/layers
define LAYOUT
import shutil, tomllib
dirs = tomllib.load(open("pyproject.toml", "rb"))["tool"]["setuptools"]["package-dir"]
shutil.rmtree("$(LAYERS)", ignore_errors=True)
for package, folder in sorted(dirs.items()):
    dest = "$(LAYERS)/" + package.replace(".", "/")
    shutil.copytree(folder, dest, ignore=shutil.ignore_patterns("__pycache__"))
endef
export LAYOUT

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -c "$$LAYOUT"
	cd $(LAYERS) && PYTHONPATH=. $(CURDIR)/$(BIN)/lint-imports --no-cache $(CURDIR)/pyproject.toml
	cd $(LAYERS) && $(CURDIR)/$(BIN)/mypy --config-file $(CURDIR)/pyproject.toml --cache-dir $(CURDIR)/.mypy_cache -p gyrogate

test: lint
	$(BIN)/python -m pytest -q -m "not field" --durations=15

# The drills of minutes each: 30 SIGKILLs of the daemon and of the store, the modem fault
# drives, the README's quick start on a fresh clone. CI runs them after `make test`.
test-field: $(STAMP)
	$(BIN)/python -m pytest -q -m field --durations=15

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .ruff_cache .mypy_cache

# Every benchmark's raw JSON under docs/bench/, where the READMEs' figures name it. The heading
# benchmark with its GPS-aided peer on every seed takes hours on a 2-core machine.
SHELL := /bin/bash
bench: $(STAMP)
	set -o pipefail; $(BIN)/gyrogate bench realtime --json | tail -n 1 > docs/bench/realtime.json
	set -o pipefail; $(BIN)/gyrogate bench blocks --json | tail -n 1 > docs/bench/blocks.json
	set -o pipefail; $(BIN)/gyrogate bench uplink --json | tail -n 1 > docs/bench/uplink.json
	set -o pipefail; $(BIN)/gyrogate bench ingest --json | tail -n 1 > docs/bench/ingest.json
	$(BIN)/gyrogate bench onair --out docs/bench/onair.json
	$(BIN)/gyrogate bench heading --jobs 2 --out docs/bench/heading.json
