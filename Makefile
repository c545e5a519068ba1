# The two README commands: `make run` and `make test`. Everything else is a helper.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.setup-done
SAMPLE := tests/data/intel_slice.clf.bz2

.PHONY: setup run test lint bench clean

setup: $(STAMP)

# open3d's wheel needs the system library libusb-1.0 to import; install it only when missing.
$(STAMP): pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
		echo "installing libusb-1.0-0 (needed by open3d)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; \
	fi
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

run: setup
	$(VENV)/bin/slamd run $(SAMPLE) --out out/sample

test: setup
	$(PY) -m pytest

lint: setup
	$(VENV)/bin/ruff check slam server tests bench

bench: setup
	$(PY) bench/kummerle.py

clean:
	rm -rf $(VENV) out .pytest_cache
