# The set-up is these targets: `make test` on a fresh clone installs everything it needs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install test test-slow lint clean constraints

install: $(STAMP)

# Reinstall only when the dependency list or the pins change: a second run takes seconds.
# constraints.txt pins every package but torch to the versions the suite passed with (the
# Docker image installs with the same file); `make constraints` refreshes it.
$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

constraints:
	$(BIN)/python -m pip freeze --exclude-editable | grep -v -i -E '^(torch|pact-serving)==' > constraints.txt

lint: install
	$(BIN)/ruff check .

test: lint
	$(BIN)/python -m pytest

test-slow: install
	$(BIN)/python -m pytest -m slow

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build *.egg-info
