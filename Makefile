# Two commands on a fresh machine: `make demo` (the main job) and `make test` (the tests).
# Both create and fill .venv first; pins live in pyproject.toml only.
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
pin = $(shell grep -o '"$(1)==[^"]*"' pyproject.toml | head -n 1 | tr -d '"')

.PHONY: demo test test-slow venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(call pin,torch)"
	$(PY) -m pip install -q -e ".[test]"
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
