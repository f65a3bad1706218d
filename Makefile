# Every target sets up .venv on first use (pinned to the CPU torch wheel on this disk).
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: ablation test lint benchmark paper clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --disable-pip-version-check -c constraints.txt -e '.[dev]'
	touch $(STAMP)

# The ablation study on its default (paper) profile; finished runs are cached.
ablation: $(STAMP)
	$(BIN)/python -m studies.ablation

test: $(STAMP)
	$(BIN)/python -m pytest -q

# ruff, and the import contracts of pyproject.toml (the layers of ARCHITECTURE.md)
lint: $(STAMP)
	$(BIN)/ruff check cbfirl solvers studies tests
	$(BIN)/lint-imports

benchmark: $(STAMP)
	$(BIN)/python -m studies.env_benchmark

# The paper, from the committed (or freshly generated) tables and figures.
paper:
	cd paper && latexmk -pdf -interaction=nonstopmode -halt-on-error main.tex

clean:
	rm -rf $(VENV) .pytest_cache
	cd paper && latexmk -C main.tex >/dev/null 2>&1 || true
