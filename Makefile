# Two commands on a fresh machine: `make run` (the main job) and `make test`.
# Both create .venv once and install the package into it; later runs reuse it.
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
OUT ?= out

.PHONY: run test lint bench

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/cobot run examples/busy_day --rerun save:$(OUT)/main.rrd --json $(OUT)/main.json

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/python -m pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check .
