# Every target creates .venv from nothing (only a Python 3.11+ is needed) and installs into it.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
OUT    ?= results
CASE   ?=
CASE_ARG := $(if $(CASE),--case $(CASE),)
STAMP  := $(VENV)/.installed

.PHONY: all demo demo-select test reproduce bench clean

all: test

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

reproduce: $(STAMP)
	$(PY) -m casestudy.reproduce --out $(OUT) $(CASE_ARG)

demo: $(STAMP)
	$(PY) -m casestudy.demo --out $(OUT) $(CASE_ARG)

# three steering suppliers of different quality; controller-node select ranks them (docs/selection.md)
demo-select: $(STAMP)
	$(PY) -m casestudy.demo_select --out $(OUT)

bench: $(STAMP)
	$(PY) benchmarks/run.py

clean:
	rm -rf $(VENV) results .pytest_cache
