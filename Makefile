# Every target creates .venv from nothing (only a Python 3.11+ is needed) and installs into it.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
OUT    ?= results
CASE   ?=
CASE_ARG := $(if $(CASE),--case $(CASE),)
STAMP  := $(VENV)/.installed
# make demo VIEW=1: the live view at http://127.0.0.1:$(VIEW_PORT)/ (0: any free port), bench on the wall clock
VIEW   ?=
VIEW_PORT ?= 8765
VIEW_ARG := $(if $(VIEW),--view 127.0.0.1:$(VIEW_PORT),)
CHROMIUM := $(VENV)/.chromium

.PHONY: all demo demo-select test test-privileged reproduce bench clean

all: test

# (the pip that comes with Python 3.11+ installs this editable project as it is: no upgrade first;
# it byte-compiles what it installs one file at a time, compileall on every core is 5 s faster;
# the project's own packages too: where PYTHONDONTWRITEBYTECODE is set, every node and command-line
# process would compile them again, a stale .pyc is simply not used)
PACKAGES := protocol actuator_node controller_node casestudy
# not byte-compiled: what no test or node imports (the libraries' own tests, the installers; 4 s)
NO_COMPILE := /(tests?|pip|setuptools|pkg_resources|_distutils_hack|pygments)/
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --no-compile -e '.[test]'
	$(PY) -m compileall -q -j 0 -x '$(NO_COMPILE)' $(VENV)/lib $(PACKAGES) >/dev/null || true     # (pip skips what does not compile, too)
	touch $(STAMP)

# the live view's browser test (tests/test_view.py) needs Chromium: the Debian package, when apt-get exists
$(CHROMIUM): | $(STAMP)
	command -v chromium >/dev/null || (command -v apt-get >/dev/null && (apt-get install -y -q chromium >/dev/null 2>&1 || (apt-get update -q >/dev/null 2>&1 && apt-get install -y -q chromium >/dev/null 2>&1))) || true
	touch $(CHROMIUM)

# two workers (pytest-xdist, one test file per worker at a time, the longest files first: conftest's
# FILE_SECONDS), then alone the tests marked
# serial (they assert a timing bound that the other worker's load would blur; only the files that
# have any are collected); TEST_JOBS=1: serial. Tests marked privileged (they change the machine:
# kernel trace settings, network namespaces) are skipped here: make test-privileged, as root.
TEST_JOBS ?= 2
SERIAL_FILES = $(shell grep -l 'mark\.serial' tests/test_*.py)
test: $(STAMP) $(CHROMIUM)
	$(PY) -m pytest -q -n $(TEST_JOBS) --dist loadfile --no-loadscope-reorder -m "not serial"
	$(if $(SERIAL_FILES),$(PY) -m pytest -q -m serial $(SERIAL_FILES))

# each privileged test alone, in a pytest of its own (root; the kernel trace test also needs
# tracefs mounted: mount -t tracefs nodev /sys/kernel/tracing; nothing here mounts it)
test-privileged: $(STAMP)
	CASCADE_TEST_KERNEL_TRACE=1 $(PY) -m pytest -q -m privileged tests/test_trace.py
	CASCADE_TEST_NETNS=1 $(PY) -m pytest -q -m privileged tests/test_two_hosts.py

reproduce: $(STAMP)
	$(PY) -m casestudy.reproduce --out $(OUT) $(CASE_ARG)

demo: $(STAMP)
	$(PY) -m casestudy.demo --out $(OUT) $(CASE_ARG) $(VIEW_ARG)

# three steering suppliers of different quality; controller-node select ranks them (docs/selection.md)
demo-select: $(STAMP)
	$(PY) -m casestudy.demo_select --out $(OUT)

bench: $(STAMP)
	$(PY) benchmarks/run.py

clean:
	rm -rf $(VENV) results .pytest_cache
