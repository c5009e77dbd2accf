# Two commands are all the set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test install clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# Reinstall when the package metadata changes; the install is editable, so code edits need nothing.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[all,test]'
	touch $(STAMP)

install: $(STAMP)

# At the paper's highest threshold, P_TS = -60 dBm, where about one position in seven adapts
# (at the config's first, -75 dBm, only 3 of 1380 do, and the demo would show almost no algorithm).
demo: $(STAMP)
	$(BIN)/ris-testbed demo --config deploy/testbed.yaml --threshold-dbm -60 --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) out .pytest_cache
