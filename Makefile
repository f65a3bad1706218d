# Every target sets up .venv on first use (pinned to the CPU torch wheel on this disk).
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

REF := .venv-reference
REF_STAMP := $(REF)/.installed

.PHONY: ablation test test-all lint benchmark reference paper clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --disable-pip-version-check -c constraints.txt -e '.[dev,qp]'
	touch $(STAMP)

# The ablation study on its default (paper) profile; finished runs are cached.
ablation: $(STAMP)
	$(BIN)/python -m studies.ablation

# the suite without the slow end-to-end tests (marked slow); test-all runs them too, as CI does
test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

test-all: $(STAMP)
	$(BIN)/python -m pytest -q

# ruff, and the import contracts of pyproject.toml (the layers of docs/architecture.md)
lint: $(STAMP)
	$(BIN)/ruff check cbfirl solvers studies tests
	$(BIN)/lint-imports

benchmark: $(STAMP)
	$(BIN)/python -m studies.env_benchmark

# The reference stack (imitation 1.0.1 + SB3 2.2.1 pin gymnasium ~0.29, so a venv of its
# own), its tests and the smoke profile of python -m studies.reference.
$(REF_STAMP): pyproject.toml constraints.txt
	test -x $(REF)/bin/python || $(PYTHON) -m venv $(REF)
	$(REF)/bin/python -m pip install -q --disable-pip-version-check -c constraints.txt \
		'imitation==1.0.1' 'stable-baselines3==2.2.1' 'pytest>=8' -e .
	touch $(REF_STAMP)

reference: $(REF_STAMP)
	$(REF)/bin/python -m pytest -q -p no:cacheprovider tests/studies/test_reference.py
	$(REF)/bin/python -m studies.reference --profile smoke

# The paper, from the committed (or freshly generated) tables and figures.
paper:
	cd paper && latexmk -pdf -interaction=nonstopmode -halt-on-error main.tex

clean:
	rm -rf $(VENV) $(REF) .pytest_cache
	cd paper && latexmk -C main.tex >/dev/null 2>&1 || true
