# disco — make targets. Four environments, each created on first use:
#   .venv        development (numpy 2.x): demo, bench, extension, test-numpy2
#   .venv-bpy    bpy 5.0.1 from PyPI, which pins numpy 1.26.4 (the numpy Blender 4.2-5.0 ships): make test
#   .venv-bpy42  bpy 4.2 LTS (Python 3.11, numpy 1.26.4): make test's Blender suite
#   .venv-bpy53  bpy 5.3 (Python 3.13, the numpy 2.x that bpy 5.3 asks for): make test's Blender suite
PYTHON ?= $(shell command -v python3.11 || command -v python3)
# Python 3.13 for bpy 5.1+: on PATH, else pyenv's (a pyenv shim without 3.13 selected does not count)
PYTHON313 ?= $(shell for p in python3.13 $$HOME/.pyenv/versions/3.13*/bin/python3.13; do \
	$$p -c 'import sys; assert sys.version_info[:2] == (3, 13)' >/dev/null 2>&1 && { echo $$p; break; }; done)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
BPY_VERSION := 5.0.1
BPY_LTS_VERSION := 4.2.23
BPY_CURRENT_VERSION := 5.3.1
BLENDER_NUMPY := 1.26.4

.PHONY: test test-numpy2 fuzz demo bench bench-accuracy bench-calibration bench-blender blender-figures validate \
	validate-tuning extension clean venv soak

venv: $(STAMP)

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need Python 3.11 (set PYTHON=...)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

# every test, core and Blender (tests/blender: headless bpy; DISCO_REQUIRE_BPY makes a missing bpy an
# error instead of a skip), on the numpy Blender ships
VENV_BPY := .venv-bpy
$(VENV_BPY)/.installed: pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need Python 3.11 (set PYTHON=...)"; exit 1; }
	test -x $(VENV_BPY)/bin/python || $(PYTHON) -m venv $(VENV_BPY)
	$(VENV_BPY)/bin/python -m pip install --quiet --upgrade pip
	$(VENV_BPY)/bin/python -m pip install --quiet "bpy==$(BPY_VERSION)" "numpy==$(BLENDER_NUMPY)" -e ".[test]"
	touch $(VENV_BPY)/.installed

VENV_BPY42 := .venv-bpy42
$(VENV_BPY42)/.installed: pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need Python 3.11 (set PYTHON=...)"; exit 1; }
	test -x $(VENV_BPY42)/bin/python || $(PYTHON) -m venv $(VENV_BPY42)
	$(VENV_BPY42)/bin/python -m pip install --quiet --upgrade pip
	$(VENV_BPY42)/bin/python -m pip install --quiet "bpy==$(BPY_LTS_VERSION)" "numpy==$(BLENDER_NUMPY)" -e ".[test]"
	touch $(VENV_BPY42)/.installed

VENV_BPY53 := .venv-bpy53
$(VENV_BPY53)/.installed: pyproject.toml
	@test -n "$(PYTHON313)" || { echo "need Python 3.13 for bpy $(BPY_CURRENT_VERSION) (set PYTHON313=...)"; exit 1; }
	test -x $(VENV_BPY53)/bin/python || $(PYTHON313) -m venv $(VENV_BPY53)
	$(VENV_BPY53)/bin/python -m pip install --quiet --upgrade pip
	$(VENV_BPY53)/bin/python -m pip install --quiet "bpy==$(BPY_CURRENT_VERSION)" -e ".[test]"
	touch $(VENV_BPY53)/.installed

# every test on bpy 5.0.1; the Blender suite again on Blender 4.2 LTS and on the current Blender (Python 3.13)
test: $(VENV_BPY)/.installed $(VENV_BPY42)/.installed $(VENV_BPY53)/.installed
	DISCO_REQUIRE_BPY=1 $(VENV_BPY)/bin/python -m pytest -q
	DISCO_REQUIRE_BPY=1 $(VENV_BPY42)/bin/python -m pytest -q -p no:cacheprovider tests/blender
	DISCO_REQUIRE_BPY=1 $(VENV_BPY53)/bin/python -m pytest -q -p no:cacheprovider tests/blender

# the core suite on numpy 2.x as well (the CLI and library run on either); the long end-to-end runs
# (marked slow: repeated processing of one capture) run on numpy 1.26 in `make test`, and every module they
# call is also exercised here by the shorter tests
test-numpy2: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider -m "not slow" tests/core

# 22,500 fuzzed inputs (2,500 per type: capture manifest, model.json, light, camera, scene, rig and plan files, EXR
# frames, meshes) and
# kill -9 of `disco process` at 20 random points (docs/reliability.md; ~20 min)
fuzz: $(STAMP)
	DISCO_FUZZ_EXAMPLES=2500 $(PY) -m pytest -q -p no:cacheprovider tests/core/test_fuzz_inputs.py
	$(PY) -m disco_core.report.kill_test --kills 20 --out fuzz_out/kill

# the Blender extension: dist/disco-<version>-<platform>.zip for linux-x64, windows-x64, macos-arm64
# (wheels cached in wheels/; see tools/build_extension.py)
extension: $(STAMP)
	$(PY) tools/build_extension.py

demo: $(STAMP)
	$(VENV)/bin/disco demo --out demo_out

bench: $(STAMP)
	$(VENV)/bin/disco bench all --out bench_out

# live relighting in Blender on the demo cow (updates per second; builds the demo first), and the pictures of
# docs/blender.md (960 x 540, the relit cow next to its Cycles twin; ~10 min)
bench-blender: $(VENV_BPY)/.installed demo_out/cow.disco
	$(VENV_BPY)/bin/python tools/blender_bench.py --model demo_out/cow.disco

blender-figures: $(VENV_BPY)/.installed demo_out/cow.disco
	$(VENV_BPY)/bin/python tools/blender_figures.py --model demo_out/cow.disco --out bench_out/blender_figures --docs docs

demo_out/cow.disco: $(STAMP)
	$(VENV)/bin/disco demo --out demo_out

# the accuracy-versus-time sweep (10-20 min); add --docs docs to regenerate docs/accuracy-vs-time.md
bench-accuracy: $(STAMP)
	$(VENV)/bin/disco bench accuracy --out bench_out/accuracy

# the held-out validation scenes (disco_core/data/validation): simulate once (cached in validation_out/;
# the Monte Carlo scenes take tens of minutes each), process with the defaults, evaluate; writes
# docs/validation.md and its figures. validate-tuning: the tuning scenes' sweep of processing variants
# (docs/tuning-sweep.md; docs/tuning.md says what was chosen from it), where the defaults are chosen
validate: $(STAMP)
	$(VENV)/bin/disco bench validation --split held-out --out validation_out --docs docs

validate-tuning: $(STAMP)
	$(VENV)/bin/disco bench validation --split tuning --sweep --out validation_out --docs docs

# calibration against known answers (~2-4 min): intrinsics, object pose, projector, laser drift; a table
# with PASS/FAIL per line against the issue's limits (exit 1 on a FAIL)
bench-calibration: $(STAMP)
	$(VENV)/bin/disco bench calibration --out bench_out

# the acquisition soak test, long version (~10 min): 200 simulated scans over ptys with random device
# faults and host crashes, each resumed until complete and compared with a fault-free scan; the last line
# is "soak: R runs, F faults injected, L frames lost, D frames duplicated, C corrupt"
soak: $(STAMP)
	$(PY) -m disco_core.rig.soak --runs 200

clean:
	rm -rf demo_out bench_out validation_out .pytest_cache build dist
