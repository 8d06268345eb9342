# The two set-up commands of the README: `make demo` and `make test`. Each creates .venv on first use.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo demo-real test lint install browser bench bench-deps bench-orbslam3 clean

$(BIN)/photoloc: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt torch torchvision
	$(BIN)/pip install --quiet -c constraints.txt -e '.[dev]'
	touch $(BIN)/photoloc

install: $(BIN)/photoloc

# Debian's chromium + chromium-driver for the live page's browser test (tests/test_serve.py); installed when
# missing and we are root (CI's fresh machine), otherwise that test skips with a reason.
browser:
	@if [ ! -x /usr/bin/chromium ] || [ ! -x /usr/bin/chromedriver ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null; \
	  else echo "make browser: not root: install chromium and chromium-driver to run the page test"; fi; \
	fi

# Open3D 0.20 (benchmarks/bench_mapping.py's library baseline, the `bench` extra) and the Debian libusb it links to
bench-deps: install
	@if ! ldconfig -p | grep -q libusb-1.0.so.0; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	  else echo "make bench-deps: not root: install libusb-1.0-0 for Open3D"; fi; \
	fi
	$(BIN)/pip install --quiet -c constraints.txt -e '.[bench]'

# ORB-SLAM3 (pyorbslam3, GPL-3.0: benchmarks/bench_mapping.py --orbslam3 only, never imported by photoloc) and the
# Debian libraries its wheel links to
bench-orbslam3: install
	@if ! ldconfig -p | grep -q libOpenGL.so.0 || ! ldconfig -p | grep -q libSM.so.6; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libgl1 libegl1 libopengl0 \
	      libsm6 libice6 libx11-6 libxext6 >/dev/null; \
	  else echo "make bench-orbslam3: not root: install libgl1 libegl1 libopengl0 libsm6 libice6 libx11-6 libxext6"; fi; \
	fi
	$(BIN)/pip install --quiet -c constraints.txt -e '.[bench-gpl]'

demo: install
	$(BIN)/photoloc demo

demo-real: install
	$(BIN)/photoloc demo --real

test: install browser
	$(BIN)/python -m pytest -q -n auto --dist loadfile  # one worker per core, each test file on one worker

lint: install
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info
