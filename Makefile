# One command sets up and runs the demo; one sets up and runs the tests.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test lint clean

$(BIN)/sadnet-sfm: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[dev]"
	touch $@

setup: $(BIN)/sadnet-sfm

demo: setup
	$(BIN)/sadnet-sfm demo --out outputs/demo --overwrite

test: setup
	$(BIN)/python -m pytest -q

lint: setup
	$(BIN)/ruff check sadnet_sfm datasets pipelines tests

clean:
	rm -rf $(VENV) outputs
