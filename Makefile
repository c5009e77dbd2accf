# Two commands are all the set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test test-fast promise-checks install clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# Reinstall when the package metadata changes; the install is editable, so code edits need nothing.
# uv (Astral's installer, from PyPI) puts the ~70 wheels in place, bytecode compiled on both cores,
# in about 9 s where pip takes about 30 s on 2 cores: most of `make test`'s set-up on a fresh clone.
# Compiled at install, not at first import: 4 s here saves about 28 s of the first suite's run,
# whose workers, daemons and Dask workers would each compile the same modules at once (where
# PYTHONDONTWRITEBYTECODE is set, tests/bytecode_cache.py links them to this bytecode). uv reads
# no pip.conf, so where it cannot install (an index only pip is configured for, no uv wheel for
# the platform) pip does.
$(STAMP): pyproject.toml | $(BIN)/python
	( $(BIN)/python -m pip install --quiet uv \
	  && $(BIN)/uv pip install --quiet --compile-bytecode --python $(BIN)/python -e '.[all,test]' ) \
	|| { echo "uv could not install here; pip installs instead (about 30 s)"; \
	     $(BIN)/python -m pip install --quiet -e '.[all,test]'; }
	touch $(STAMP)

install: $(STAMP)

# At the paper's highest threshold, P_TS = -60 dBm, where about one position in seven adapts
# (at the config's first, -75 dBm, only 3 of 1380 do, and the demo would show almost no algorithm).
demo: $(STAMP)
	$(BIN)/ris-testbed demo --config deploy/testbed.yaml --threshold-dbm -60 --out out/demo

# Everything, two workers per core (tests/conftest.py; worksteal: the long process tests do not end
# up queued behind one worker).
test: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --dist worksteal

# The edit-test loop: the in-memory tests, without those that start processes (tests/conftest.py).
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --dist worksteal -m "not slow"

# How many checks test each promise of docs/reliability.md: diff against another checkout's
# (`$(BIN)/python tests/promise_asserts.py --root OTHER`) to show a change to the suite dropped none.
promise-checks: $(STAMP)
	$(BIN)/python tests/promise_asserts.py

clean:
	rm -rf $(VENV) out .pytest_cache
