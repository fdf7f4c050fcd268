# Two commands on a fresh machine: `make run` (the main job) and `make test`.
# Both create .venv once and install into it exactly the versions pinned (with hashes) in
# requirements.lock, then the package itself (editable, no dependencies); later runs reuse it.
# `make lock` refreshes the lock after a change to pyproject.toml's requirements (keeping the
# other pins), `make lock-upgrade` moves every pin to the newest version the index serves.
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
LOCK := requirements.lock
OUT ?= out
# no index or find-links lines in the lock: it resolves from the machine's pip configuration
COMPILE = $(VENV)/bin/pip-compile --quiet --extra dev --generate-hashes --strip-extras \
	--allow-unsafe --no-emit-index-url --no-emit-find-links -o $(LOCK)

.PHONY: run test lint bench lock lock-upgrade

$(STAMP): pyproject.toml $(LOCK)
	test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --require-hashes -r $(LOCK)
	$(VENV)/bin/python -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

lock: $(STAMP)
	$(COMPILE) pyproject.toml
	$(MAKE) $(STAMP)

lock-upgrade: $(STAMP)
	$(COMPILE) --upgrade pyproject.toml
	$(MAKE) $(STAMP)

run: $(STAMP)
	$(VENV)/bin/cobot run examples/busy_day --rerun save:$(OUT)/main.rrd --json $(OUT)/main.json

# Two workers (pytest-xdist): the tests pick free ports and their own tmp paths; a module
# whose module-scoped fixture is costly carries an xdist_group mark (one worker builds it).
TEST_WORKERS ?= 2
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/python -m pytest -n $(TEST_WORKERS) --dist loadgroup

lint: $(STAMP)
	$(VENV)/bin/ruff check .
