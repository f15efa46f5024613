# Two entry points do all set-up from a fresh clone: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: setup demo test bench lint clean install

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/system-deps.sh
	scripts/system-deps.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: setup
	$(VENV)/bin/cellctl simulate

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) benchmarks/run_all.py

lint: setup
	$(VENV)/bin/ruff check cellctl devices tests benchmarks scripts

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

# The systemd service on the cell PC (docs/service.md); as root. INSTALL_ARGS=--dry-run to preview.
install:
	scripts/install.sh $(INSTALL_ARGS)
