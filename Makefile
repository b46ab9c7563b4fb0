# disco — make targets. Everything runs in .venv, created on first use.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test test-numpy126 demo bench clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need Python 3.11 (set PYTHON=...)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

# the numpy Blender ships (4.2-5.0) and the bpy 5.0.1 wheel pins: every part must work on it too
VENV126 := .venv-numpy126
$(VENV126)/.installed: pyproject.toml
	test -x $(VENV126)/bin/python || $(PYTHON) -m venv $(VENV126)
	$(VENV126)/bin/python -m pip install --quiet --upgrade pip
	$(VENV126)/bin/python -m pip install --quiet "numpy==1.26.4" -e ".[test]"
	touch $(VENV126)/.installed

test-numpy126: $(VENV126)/.installed
	$(VENV126)/bin/python -m pytest -q -p no:cacheprovider

demo: $(STAMP)
	$(VENV)/bin/disco demo --out demo_out

bench: $(STAMP)
	$(VENV)/bin/disco bench all --out bench_out

clean:
	rm -rf demo_out bench_out .pytest_cache
