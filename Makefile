# Quick start: `make demo` runs the pipeline on the bundled demo, `make test` runs the tests.
# Each creates its own virtual environment in .venv and installs what it needs.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: venv demo test lint clean

$(BIN)/closecap: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $@

venv: $(BIN)/closecap

demo: venv
	$(BIN)/closecap calib show examples/demo/calibration/Calib.qca.txt --out out/demo

test: venv
	$(BIN)/ruff check src tests tools benchmarks
	$(BIN)/python -m pytest -q

lint: venv
	$(BIN)/ruff check src tests tools benchmarks

clean:
	rm -rf $(VENV) out
