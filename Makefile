# allocgen: `make demo` builds the demo dataset, `make test` runs the test suite.
# Both create .venv and install the pinned environment on first use; later runs install nothing.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
OUT    ?= data/demo

.PHONY: demo test bench clean system-deps lock

FIXTURES := data/fixtures/falcon_forest_fixture_global.pcd

demo: $(STAMP) $(FIXTURES)
	$(BIN)/allocgen build workflows/demo.yaml --out $(OUT)
	$(BIN)/allocgen validate $(OUT)
	$(BIN)/allocgen report $(OUT)
	@echo "demo dataset: $(OUT) (manifest: $(OUT)/manifest.json, report: $(OUT)/report/index.html)"

# The M3ED-like forest map (and the other fixture formats) the demo workflow reads.
$(FIXTURES): tests/fixtures/make_fixtures.py | $(STAMP)
	$(BIN)/python tests/fixtures/make_fixtures.py data/fixtures

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	@for b in tests/bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

$(BIN)/python:
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "allocgen needs Python >= 3.11 (found $$($(PYTHON) --version)); set PYTHON=python3.11"; exit 2; }
	$(PYTHON) -m venv $(VENV)

$(STAMP): requirements.lock pyproject.toml | $(BIN)/python
	@$(MAKE) --no-print-directory system-deps
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -r requirements.lock
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	@touch $(STAMP)

# Open3D's wheel links libusb-1.0 (Debian: libusb-1.0-0); without it `import open3d` fails.
system-deps:
	@if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		echo "installing libusb-1.0-0 (needed by Open3D)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	else \
		echo "Open3D needs libusb-1.0; run: sudo apt-get install -y libusb-1.0-0"; exit 2; \
	fi

# Regenerate requirements.lock from a fresh resolve of pyproject.toml's pins.
lock: | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	{ sed -n '1,5p' requirements.lock; $(BIN)/python -m pip freeze --exclude-editable | grep -vE '^(torch|open3d(-cpu)?)=='; } > requirements.lock.new
	mv requirements.lock.new requirements.lock

clean:
	rm -rf $(VENV) data build *.egg-info
