# basecal: two set-up commands on a fresh machine, `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.installed
TSTAMP := $(VENV)/.installed-test
export PYOPENGL_PLATFORM ?= egl

.PHONY: demo test install install-test bench clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip

# torch first and pinned, so that kornia does not pull a multi-GB CUDA build.
$(STAMP): $(PY) pyproject.toml
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e .
	touch $@

# the limb fit's kernel compiled ahead of time (pipeline/vision/_limb_aot*.so, ~10 s): without it,
# or when it is stale, the fit compiles the same kernel at its first use (numba's JIT, +0.5 s import)
LIMB_AOT := $(VENV)/.limb-aot
$(LIMB_AOT): $(STAMP) pipeline/vision/limb_kernel.py pipeline/vision/limb_basis.py pipeline/aot.py
	$(PY) -m pipeline.vision.limb_kernel && touch $@ || { test -z "$$CI" && echo "warning: no C compiler? the limb fit will compile at its first use"; }

# the weighted ML's terms compiled ahead of time (pipeline/estimation/_ml_aot*.so, ~7 s): without it,
# or when it is stale, single estimates use numpy's forms (the same numbers, 2-3x the time); a failed
# build (no compiler) leaves no stamp, so the next make tries again
ML_AOT := $(VENV)/.ml-aot
$(ML_AOT): $(STAMP) pipeline/estimation/compiled.py pipeline/estimation/ml_aot.py pipeline/aot.py
	$(PY) -m pipeline.estimation.compiled && touch $@ || { test -z "$$CI" && echo "warning: no C compiler? single estimates will use numpy's forms"; }

# the PNG unfilter compiled ahead of time (pipeline/io/_png_aot*.so, ~5 s): without it, or when it
# is stale, every image is decoded by OpenCV (the same pixels, ~2.5x the time)
PNG_AOT := $(VENV)/.png-aot
$(PNG_AOT): $(STAMP) pipeline/io/png_kernel.py pipeline/aot.py
	$(PY) -m pipeline.io.png_kernel && touch $@ || { test -z "$$CI" && echo "warning: no C compiler? images will be decoded by OpenCV"; }

AOT := $(LIMB_AOT) $(ML_AOT) $(PNG_AOT)

$(TSTAMP): $(AOT)
	$(PIP) install -q -e '.[test]'
	touch $@

install: $(AOT)
install-test: $(TSTAMP)

demo: $(AOT)
	$(VENV)/bin/basecal demo

# the report's screenshot test needs Debian's headless Chromium: installed here
# (it skips without it outside CI, and fails without it in CI)
test: $(TSTAMP)
	bash .ci/install-chromium.sh || echo "warning: could not install chromium; the report screenshot test will skip (or fail in CI)"
	$(PY) -m pytest -q

# every benchmark, and the one table of their figures and targets: benchmarks/results.json
# (BENCH_ARGS="--quick" for a smoke run, "--only run,extract" for some)
bench: $(AOT)
	$(PY) benchmarks/run_all.py $(BENCH_ARGS)

clean:
	rm -rf $(VENV) *.egg-info pipeline/vision/_limb_aot*.so pipeline/vision/_limb_table-* pipeline/estimation/_ml_aot*.so pipeline/io/_png_aot*.so
