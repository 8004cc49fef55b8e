# Two commands on a fresh machine: `make serve` and `make test`.
# The virtual environment is rebuilt only when pyproject.toml changes.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
BIN := $(VENV)/bin
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: serve test test-cluster lint venv system-deps clean

venv: $(STAMP)

# libusb-1.0-0 for open3d, chromium for the web page's browser tests (Playwright drives the system's Chromium)
system-deps:
	@dpkg -s libusb-1.0-0 chromium >/dev/null 2>&1 || { \
		echo "installing Debian packages libusb-1.0-0 and chromium"; \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		$$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libusb-1.0-0 chromium; }

$(STAMP): pyproject.toml | system-deps
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch first and pinned: an unpinned torch pulls a multi-GB CUDA build
	$(BIN)/pip install --quiet torch==2.13.0
	# setuptools' notice that folders named like a package in the working directory take precedence over it
	# (here they are the package itself) is its only output; the filter keeps the install quiet
	PYTHONWARNINGS="ignore:Editable installation" $(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .

test: lint
	$(BIN)/python -m pytest -q --ignore=tests/test_local_cluster.py

# the one-machine scale-out deployment (docker/local-cluster.sh) and its faults, about 3 minutes (docs/scale.md)
test-cluster: $(STAMP)
	$(BIN)/python -m pytest -q tests/test_local_cluster.py

serve: $(STAMP)
	$(BIN)/lidarplace serve --host $(HOST) --port $(PORT)

clean:
	rm -rf $(VENV)
