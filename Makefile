# Both targets create .venv in the checkout and install the project into it on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/demewalk run --demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

# Never runs/ as a whole: it holds the committed run archives (runs/*.dwa) and every local run
# database beside them. Only the demo's pictures, which `make run` draws again, go.
clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache runs/demo-fig6.png runs/demo-report
