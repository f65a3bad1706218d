# Every target sets up .venv on first use (pinned to the CPU torch wheel on this disk).
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test lint benchmark clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --disable-pip-version-check -c constraints.txt -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check cbfirl solvers studies tests

benchmark: $(STAMP)
	$(BIN)/python -m studies.env_benchmark

clean:
	rm -rf $(VENV) .pytest_cache
