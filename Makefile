# Two commands do everything on a fresh Debian 12 / Python 3.11 machine:
#   make demo   set up, then run the main job on the embedded sample
#   make test   set up, then run ruff and the test suite
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# Reinstall when the dependency pins change.
STAMP  := $(VENV)/.installed-$(shell cat setup.py | sha1sum | cut -c1-12)
DEMO_OUT ?= out/demo

.PHONY: setup demo test lint bench clean

setup: $(STAMP)

$(STAMP): setup.py
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# torch first and exactly pinned: it resolves to the CPU build on local disk, not a multi-GB CUDA build.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[ros,test]'
	@rm -f $(VENV)/.installed-*
	@touch $@

test: setup
	$(PY) -m ruff check .
	$(PY) -m pytest

lint: setup
	$(PY) -m ruff check .

demo: setup
	$(PY) -m rodyn_ros.demo --out $(DEMO_OUT)

bench: setup
	$(PY) bench/bag2dataset.py

clean:
	rm -rf $(VENV) out build *.egg-info .pytest_cache .ruff_cache
