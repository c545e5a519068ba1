# The two README commands: `make run` and `make test`. Everything else is a helper.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.setup-done
SAMPLE := tests/data/intel_slice.clf.bz2
URL    := http://127.0.0.1:8000

.PHONY: setup run test lint bench clean

setup: $(STAMP)

# System packages, each installed only when missing (one apt-get for all):
# libusb-1.0-0 because open3d's wheel needs it to import; chromium for the dashboard's
# browser test (tests/test_dashboard.py drives /usr/bin/chromium with Playwright).
$(STAMP): pyproject.toml
	@missing=""; \
	ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || missing="$$missing libusb-1.0-0"; \
	command -v chromium >/dev/null 2>&1 || missing="$$missing chromium"; \
	if [ -n "$$missing" ]; then \
		echo "installing system packages:$$missing"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	fi
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	@# numba's kernels compiled once into their cache, so that the service's first
	@# requests (make run) do not wait ~40 s for compilation
	$(PY) docker/warm_numba.py
	@touch $(STAMP)

# The service on 127.0.0.1:8000 with its store in ./data; the bundled sample is replayed
# into the map `demo` (once: a map that already has scans is left as it is). Ctrl-C stops.
run: setup
	@$(VENV)/bin/slamd serve --host 127.0.0.1 --port 8000 --data-dir data & pid=$$!; \
	trap 'kill $$pid 2>/dev/null' INT TERM EXIT; \
	for i in $$(seq 100); do $(PY) -c "import httpx; httpx.get('$(URL)/healthz')" 2>/dev/null && break; sleep 0.3; done; \
	if $(PY) -c "import httpx, sys; r = httpx.get('$(URL)/maps/demo'); sys.exit(0 if r.is_success and r.json()['scans'] > 0 else 1)"; then \
		echo "map demo already has scans; not replaying"; \
	else \
		$(VENV)/bin/slamd replay $(SAMPLE) --url $(URL) --map demo --fast; \
	fi; \
	echo "dashboard: $(URL)/   (Ctrl-C stops the service)"; \
	wait $$pid

test: setup
	$(PY) -m pytest

lint: setup
	$(VENV)/bin/ruff check slam server tests bench

bench: setup
	$(PY) bench/kummerle.py

clean:
	rm -rf $(VENV) out .pytest_cache
