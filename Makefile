# Quick start (each target sets itself up on a fresh machine):
#   make demo   runs the whole pipeline on the bundled Pose2Sim demo videos and prints the report path
#   make test   runs the linter, the type checker and the test suite
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
EXTRAS ?= test,render,detect
DEMO_OUT ?= out/demo

.PHONY: venv demo test test-fast lint typecheck format system-deps system-deps-render bench clean

$(VENV)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[$(EXTRAS)]'
	touch $@

venv: $(VENV)/.installed

# Debian packages used by the renderer (Mesa EGL) and by the report test (chromium).
# Installed only when missing and when we may (root); otherwise those tests skip locally.
# The demo needs only Mesa EGL (overlays and renders): system-deps-render.
system-deps: system-deps-render
	@if ! command -v chromium >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "installing chromium (apt-get)"; \
	    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	      chromium >/dev/null; \
	  else echo "note: chromium missing; install it for the report test"; fi; \
	fi

system-deps-render:
	@if ! ldconfig -p | grep -q libEGL_mesa; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "installing Mesa EGL (apt-get)"; \
	    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	      libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null; \
	  else echo "note: Mesa EGL missing; install it for the overlays, renders and their tests"; fi; \
	fi

demo: venv system-deps-render
	$(BIN)/closecap detect export
	$(BIN)/closecap run --videos examples/demo/videos \
	  --calib examples/demo/calibration/Calib.qca.txt --out $(DEMO_OUT) --overlays all

test: venv system-deps
	$(BIN)/ruff check src tests tools benchmarks
	$(BIN)/ruff format --check src tests tools benchmarks
	$(BIN)/mypy
	$(BIN)/python -m pytest -q

# The quick loop while developing: lint and every test not marked slow.
test-fast: venv
	$(BIN)/ruff check src tests tools benchmarks
	$(BIN)/python -m pytest -q -m "not slow"

format: venv
	$(BIN)/ruff format src tests tools benchmarks

# mypy over cameras body fit track io pipeline ([tool.mypy] in pyproject.toml)
typecheck: venv
	$(BIN)/mypy

lint: venv
	$(BIN)/ruff check src tests tools benchmarks
	$(BIN)/ruff format --check src tests tools benchmarks

bench: venv
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b --write || exit 1; done
	$(BIN)/python tools/assemble_benchmarks.py

clean:
	rm -rf $(VENV) out
