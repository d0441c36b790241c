# The set-up is these targets: `make test` on a fresh clone installs everything it needs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install test test-slow lint demo bench clean constraints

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

# The main job: the whole system (default model, backbone, heads, monitor) and one closed-loop
# simulated robot for about a minute; report in reports/demo/. Ends by itself.
demo: install
	$(BIN)/python -m clients.demo

# Latency and capacity sweep over layers {3, 6, 12, 24} and robot counts, with the paper-style
# baseline; minutes. Results in reports/loadtest/ and docs/images/loadtest_sweep.png.
bench: install
	$(BIN)/python loadtests/latency.py --sweep --baseline --json reports/loadtest/sweep.json --png docs/images/loadtest_sweep.png

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build *.egg-info
