# Two set-up commands for a fresh machine: `make demo` and `make test`.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test install clean

$(PY):
	$(PYTHON) -m venv $(VENV)

# torch is pinned to the local CPU wheel first so the `torch>=2.11` requirement is already met
# and pip never pulls a CUDA build. The last step compiles the refinement's numba kernels once
# (~20 s) into their cache, so no later run pays for it. The metadrive extra (metadrive-simulator
# 0.4.3, for `hpp simulate --sim metadrive` and tests/sim/test_metadrive.py) leaves the numpy,
# torch, numba and highway-env versions as they are (checked with pip freeze before / after).
$(STAMP): $(PY) pyproject.toml
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev,train,sim,metadrive]'
	$(PY) -c 'from hpp.refine import compiled; compiled.main()'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/hpp demo --out demo_out

test: $(STAMP)
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) demo_out
