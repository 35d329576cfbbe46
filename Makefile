# Two entry points for a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
# Blender (bpy) pins numpy < 2 and OpenImageIO needs numpy >= 2: the interop tests run Blender
# from a venv of its own (tests/interop, pipelines/blender/probe.py).
BLENDER_SPEC ?= bpy==5.0.1
BLENDER_VENV ?= .venv-blender
# bpy 5.0 is built for Python 3.11 only, whichever Python runs the rest; without one the
# Blender interop tests skip.
BLENDER_PYTHON ?= $(shell command -v python3.11 2>/dev/null)
# Intra-op threads for the demo: on a shared 2-core machine one thread is several times faster
# than two (docs/benchmarks.md); raise it on a dedicated many-core box.
THREADS ?= 1
# Test processes, one thread each (tests/conftest.py): the suite is single-threaded, so a 2-core
# CI machine runs two files at a time (pytest-xdist, a module's tests stay in one process and
# build its fixtures once). 0 runs it in this process.
TEST_WORKERS ?= 2
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
BLENDER_STAMP := $(BLENDER_VENV)/.installed

.PHONY: demo test venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

$(BLENDER_STAMP): Makefile
	@if [ -z "$(BLENDER_PYTHON)" ]; then \
		echo "no python3.11 for $(BLENDER_SPEC): the Blender interop tests will skip"; \
	else \
		$(BLENDER_PYTHON) -m venv $(BLENDER_VENV) && \
		$(BLENDER_VENV)/bin/python -m pip install --quiet --upgrade pip && \
		$(BLENDER_VENV)/bin/python -m pip install --quiet "$(BLENDER_SPEC)" && \
		touch $(BLENDER_STAMP); \
	fi

demo: $(STAMP)
	OMP_NUM_THREADS=$(THREADS) $(VENV)/bin/magicclay-usd demo --out magicclay-demo

test: $(STAMP) $(BLENDER_STAMP)
	MAGICCLAY_BLENDER_PYTHON=$(BLENDER_VENV)/bin/python $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

clean:
	rm -rf $(VENV) $(BLENDER_VENV) magicclay-demo .pytest_cache
