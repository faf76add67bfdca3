# Two entry points for a fresh machine: `make demo` and `make test`.
# Both create .venv once (re-created only when pyproject.toml or the compiled extension's source changes).
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint wheel-check bench clean-venv

$(STAMP): pyproject.toml setup.py $(wildcard drakehand/*.pyx drakehand/*/*.pyx)
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# Exit status 3 is a finished demo whose summary lists warnings (see `drakehand --help`).
demo: $(STAMP)
	$(VENV)/bin/drakehand demo || [ $$? -eq 3 ]

# Everything CI runs: lint, every test, and the wheel installed outside the checkout.
test: lint $(STAMP)
	$(VENV)/bin/python -m pytest -q
	$(VENV)/bin/python tools/check_wheel.py

# Unit tests only (well under 30 s).
test-fast: $(STAMP)
	$(VENV)/bin/python -m pytest -q tests/unit

lint: $(STAMP)
	$(VENV)/bin/ruff check .

wheel-check: $(STAMP)
	$(VENV)/bin/python tools/check_wheel.py

bench: $(STAMP)
	$(VENV)/bin/python tools/bench_kinematics.py

clean-venv:
	rm -rf $(VENV)
