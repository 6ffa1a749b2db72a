# Quick start: `make demo` and `make test` on a fresh machine (each sets itself up).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# A CPU wheel of torch lies on this machine's disk; elsewhere pip takes torch from PyPI.
WHEELS := $(wildcard /opt/wheels)
TORCH_PIN := $(if $(WHEELS),torch==2.13.0 --find-links $(WHEELS),torch)

.PHONY: venv demo test bench lint clean

$(BIN)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q $(TORCH_PIN)
	$(BIN)/pip install -q -e ".[rl,dev]"
	touch $@

venv: $(BIN)/.installed

demo: venv
	$(BIN)/auvform demo --out demo

test: venv
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n 2 tests

bench: venv
	$(BIN)/pip install -q -e ".[bench]"
	$(BIN)/python benchmarks/bench_core.py

lint: venv
	$(BIN)/ruff check --fix . && $(BIN)/ruff format --check . || true

clean:
	rm -rf $(VENV) demo runs .pytest_cache
