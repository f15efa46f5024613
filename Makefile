# Two entry points do all set-up from a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: setup demo test bench lint clean install stress

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/system-deps.sh
	scripts/system-deps.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: setup
	$(VENV)/bin/cellctl simulate

# Two workers: every test that runs the simulated cell in real time is in the xdist group
# "cell" (one worker, one cell at a time: two would need more than this machine's 2 cores);
# the other tests run beside them, so the cell's tests see a busy machine on every run.
test: setup
	$(PY) -m pytest -q -n 2 --dist loadgroup

bench: setup
	$(PY) benchmarks/run_all.py

# The suite and the demo under stress-ng --cpu 2 (issue 12's acceptance; scripts/stress-ci.sh).
stress:
	scripts/stress-ci.sh $(STRESS_ARGS)

lint: setup
	$(VENV)/bin/ruff check cellctl devices tests benchmarks scripts

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

# The systemd service on the cell PC (docs/service.md); as root. INSTALL_ARGS=--dry-run to preview.
install:
	scripts/install.sh $(INSTALL_ARGS)
