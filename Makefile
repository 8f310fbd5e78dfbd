# infogail-trl: the README's commands.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install train test lint format bench clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(shell command -v $(PYTHON) || echo python3) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.14.1 torchvision==0.29.1
	$(PY) -m pip install --quiet -e ".[dev,distributed]"
	@touch $(STAMP)

install: $(STAMP)

## Train InfoGAIL on the three-circles task with the default config and write its report.
train: $(STAMP)
	$(VENV)/bin/infogail-train experiment=circles $(ARGS)

## Lint, format check and the whole test suite.
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q $(ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

bench: $(STAMP)
	$(PY) bench/circles.py
	$(PY) bench/demos.py
	$(PY) bench/collectors.py

clean:
	rm -rf $(VENV) outputs .pytest_cache
