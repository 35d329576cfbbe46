# Two entry points for a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
# Intra-op threads for the demo: on a shared 2-core machine one thread is several times faster
# than two (docs/benchmarks.md); raise it on a dedicated many-core box.
THREADS ?= 1
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	OMP_NUM_THREADS=$(THREADS) $(VENV)/bin/magicclay-usd demo --out magicclay-demo

test: $(STAMP)
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) magicclay-demo .pytest_cache
