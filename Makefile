# allocgen: `make demo` builds the demo dataset, `make test` runs the test suite (`make test-fast`: all but the
# end-to-end tier), `make lint` checks style, types of the core and kernels, and the import layers.
# Both create .venv and install the pinned environment on first use; later runs install nothing.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
WARM   := $(VENV)/.numba-warm-stamp
OUT    ?= data/demo

.PHONY: demo test test-fast lint bench clean system-deps browser-deps lock

FIXTURES := data/fixtures/falcon_forest_fixture/falcon_forest_fixture.pcd

demo: $(STAMP) $(WARM) $(FIXTURES)
	$(BIN)/allocgen build workflows/demo.yaml --out $(OUT)
	$(BIN)/allocgen validate $(OUT)
	$(BIN)/allocgen report $(OUT)
	@echo "demo dataset: $(OUT) (manifest: $(OUT)/manifest.json, report: $(OUT)/report/index.html)"

# The M3ED-like forest sequence (and the other fixture formats) the demo workflow reads.
$(FIXTURES): tests/fixtures/make_fixtures.py | $(STAMP)
	$(BIN)/python tests/fixtures/make_fixtures.py data/fixtures

# Two pytest processes, a test module each at a time (its module fixtures are built once): the builds and
# clusters of the end-to-end tests wait on processes and disks as much as they compute.
PYTEST := $(BIN)/python -m pytest -n 2 --dist loadfile

test: $(STAMP) $(WARM) browser-deps
	$(PYTEST)

# The math and units tier: every test not marked e2e (no build, CLI run or Dask cluster end to end).
test-fast: $(STAMP) $(WARM)
	$(PYTEST) -m "not e2e"

# ruff (rules and per-file exceptions in pyproject.toml), mypy on the core and kernels, import-linter's layers.
# mypy and import-linter read packages from folders, and the installed `allocgen` maps allocgen.pipeline and
# allocgen.storage onto the top-level pipeline/ and storage/ (pyproject's package-dir): build/lint/allocgen is
# that package as a folder of links, so both see the modules under the names they are imported by.
LINT_VIEW := build/lint
lint: $(STAMP) $(LINT_VIEW)/allocgen
	$(BIN)/ruff check .
	$(BIN)/mypy
	cd $(LINT_VIEW) && $(CURDIR)/$(BIN)/lint-imports --config $(CURDIR)/pyproject.toml

$(LINT_VIEW)/allocgen:
	mkdir -p $(LINT_VIEW)/allocgen
	ln -sfn ../../../allocgen/__init__.py $(LINT_VIEW)/allocgen/__init__.py
	ln -sfn ../../../pipeline $(LINT_VIEW)/allocgen/pipeline
	ln -sfn ../../../storage $(LINT_VIEW)/allocgen/storage

bench: $(STAMP)
	@for b in tests/bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

# numba's on-disk cache of the stages' kernels (pipeline/__pycache__), made after installing and again
# whenever a pipeline module changes, so no build or Dask worker spends its first ~30 s compiling. It is
# made anew: numba checks an entry against its own file only, so a kernel calling into a changed module
# (corridors -> polytope, qp -> minco) would keep the old callee's code.
$(WARM): $(STAMP) $(wildcard pipeline/*.py)
	rm -f pipeline/__pycache__/*.nbi pipeline/__pycache__/*.nbc
	$(BIN)/python -m allocgen.pipeline.warmup
	@touch $(WARM)

# The venv is complete only once pip is in it; a failed `venv` (no ensurepip) leaves nothing behind.
$(BIN)/pip:
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "allocgen needs Python >= 3.11 (found $$($(PYTHON) --version)); set PYTHON=python3.11"; exit 2; }
	@$(PYTHON) -c 'import ensurepip' 2>/dev/null || $(MAKE) --no-print-directory system-deps
	$(PYTHON) -m venv $(VENV) || { rm -rf $(VENV); echo "python -m venv failed; on Debian: apt-get install -y python3-venv"; exit 2; }

$(STAMP): requirements.lock pyproject.toml | $(BIN)/pip
	@$(MAKE) --no-print-directory system-deps
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -r requirements.lock
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $(STAMP)

# Open3D's wheel links libusb-1.0 (Debian: libusb-1.0-0), without which `import open3d` fails; Debian's
# python3 needs python3-venv for `python3 -m venv`. Installed when root, else the command is printed.
system-deps:
	@need=""; \
	$(PYTHON) -c 'import ctypes.util, sys; sys.exit(ctypes.util.find_library("usb-1.0") is None)' || need="libusb-1.0-0"; \
	$(PYTHON) -c 'import ensurepip' 2>/dev/null || need="$$need python3-venv"; \
	if [ -z "$$need" ]; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		echo "installing $$need"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$need >/dev/null; \
	else \
		echo "allocgen needs system packages; run: sudo apt-get install -y $$need"; exit 2; \
	fi

# Debian's Chromium for the test that opens the report page headless (tests/browser.py); only `make test`
# needs it (apt-get update + install took 64 s here). Installed when root, else the test skips saying why.
browser-deps:
	@if command -v chromium >/dev/null; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		echo "installing chromium (for the report's browser test)"; \
		{ apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } \
			|| echo "chromium could not be installed: the report's browser test is skipped"; \
	else \
		echo "the report's browser test needs chromium; run: sudo apt-get install -y chromium (skipped without it)"; \
	fi

# Regenerate requirements.lock from a fresh resolve of pyproject.toml's pins.
lock: | $(BIN)/pip
	$(BIN)/python -m pip install --quiet -e '.[build,torch,test]'
	{ sed -n '1,5p' requirements.lock; { $(BIN)/python -m pip freeze --exclude-editable | grep -vE '^(torch|open3d(-cpu)?)=='; \
	  $(BIN)/python -m pip freeze --all | grep '^setuptools=='; } | sort -f; } > requirements.lock.new
	mv requirements.lock.new requirements.lock

# Only what make itself creates: downloaded maps and built datasets under data/ are yours.
clean:
	rm -rf $(VENV) data/demo data/fixtures build *.egg-info
