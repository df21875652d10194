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

$(TSTAMP): $(STAMP)
	$(PIP) install -q -e '.[test]'
	touch $@

install: $(STAMP)
install-test: $(TSTAMP)

demo: $(STAMP)
	$(VENV)/bin/basecal demo

# the report's screenshot test needs Debian's headless Chromium: installed here
# (it skips without it outside CI, and fails without it in CI)
test: $(TSTAMP)
	bash .ci/install-chromium.sh || echo "warning: could not install chromium; the report screenshot test will skip (or fail in CI)"
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) benchmarks/bench_generate.py
	$(PY) benchmarks/bench_run.py
	$(PY) benchmarks/accuracy.py
	$(PY) benchmarks/bench_blobs.py
	$(PY) benchmarks/bench_report.py

clean:
	rm -rf $(VENV) *.egg-info
