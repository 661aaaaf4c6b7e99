# Two entry points for a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint venv clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,bench,fleet]'
	touch $(STAMP)

venv: $(STAMP)

DEMO_DIR := build/demo

# The daemon on the emulators (5 simulated minutes at 5x, a live status line), then what it
# recorded: status, export from the raw blocks, and the report figure.
demo: $(STAMP)
	rm -rf $(DEMO_DIR)
	$(BIN)/gyrogate run --sim paper10 --data-dir $(DEMO_DIR) --speed 5 --duration 300
	$(BIN)/gyrogate status --data-dir $(DEMO_DIR)
	$(BIN)/gyrogate export --data-dir $(DEMO_DIR) --out $(DEMO_DIR)/csv
	$(BIN)/gyrogate report --imu $(DEMO_DIR)/csv/imu.csv --gps $(DEMO_DIR)/csv/gps.csv \
		--out $(DEMO_DIR)/report.png
	@echo "report: $(DEMO_DIR)/report.png"

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .ruff_cache
