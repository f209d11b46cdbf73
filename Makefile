# BiLoc-ROS developer entry points.
#   make test         - create .venv (Python 3.11, pinned deps), build the C extensions, run pytest (all tests)
#   make test-fast    - the same without the tests marked slow (the models' overfit runs: minutes each)
#   make lint         - ruff
#   make cross-tools  - Debian's aarch64 cross compiler and qemu-user for the kernels' aarch64 C tests (root; CI)
#   make ctest[-aarch64] - the kernels' own C test program (native / aarch64 under qemu-user)
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.biloc-installed
NATIVE := $(VENV)/.biloc-native
NATIVE_SRC := biloc_core/_projection.c biloc_core/binary/_attnquant.c $(wildcard biloc_core/kernels/*.c biloc_core/kernels/csrc/*.c biloc_core/kernels/csrc/*.h)

.PHONY: venv test test-fast lint clean ctest ctest-aarch64 cross-tools

venv: $(NATIVE)

$(STAMP): requirements.txt setup.py setup.cfg package.xml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	touch $(VENV)/COLCON_IGNORE
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

# C sources changed since the install: rebuild the extensions in place (the editable install imports them from here)
$(NATIVE): $(STAMP) $(NATIVE_SRC)
	$(PY) setup.py -q build_ext --inplace
	touch $(NATIVE)

# the whole suite (CI's command); test-fast: the local loop, without the tests marked slow (the models' overfit runs)
test: $(NATIVE)
	$(PY) -m pytest -q

test-fast: $(NATIVE)
	$(PY) -m pytest -q -m "not slow"

# C tests of the kernel core (native paths; aarch64 cross-build under qemu-user)
ctest:
	$(MAKE) -C biloc_core/kernels/csrc test

ctest-aarch64:
	$(MAKE) -C biloc_core/kernels/csrc test-aarch64

cross-tools:
	@if command -v aarch64-linux-gnu-gcc >/dev/null && command -v qemu-aarch64 >/dev/null; then :; else \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq gcc-aarch64-linux-gnu qemu-user; fi

lint: $(STAMP)
	$(VENV)/bin/ruff check biloc_core biloc_ros test

clean:
	rm -rf $(VENV) build install log *.egg-info
