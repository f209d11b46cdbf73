# BiLoc-ROS developer entry points.
#   make test   - create .venv (Python 3.11, pinned deps), install the package, run pytest
#   make lint   - ruff
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.biloc-installed
NATIVE := $(VENV)/.biloc-native
NATIVE_SRC := biloc_core/_projection.c

.PHONY: venv test lint clean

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

test: $(NATIVE)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check biloc_core biloc_ros test

clean:
	rm -rf $(VENV) build install log *.egg-info
