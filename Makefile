# Two commands on a fresh machine: `make demo` (the main job) and `make test` (the tests).
# Both create and fill .venv first from constraints.txt (the verified pins; pyproject.toml holds the
# ranges): torch at its pin first (an open range pulls a multi-GB CUDA build), then the package with
# every extra and the tests, then safety-gymnasium with --no-deps (its pygame==2.1.0 has no 3.11 wheel).
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
CONSTRAINTS := constraints.txt
pin = $(shell grep -E '^$(1)==' $(CONSTRAINTS) | head -n 1)

.PHONY: demo test test-slow venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml $(CONSTRAINTS)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(call pin,torch)"
	$(PY) -m pip install -q -c $(CONSTRAINTS) -e ".[all,test]"
	$(PY) -m pip install -q --no-deps "$(call pin,safety-gymnasium)"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) recipes/safety_online.py

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

clean:
	rm -rf $(VENV)
