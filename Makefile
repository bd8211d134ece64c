# Two commands on a fresh machine: `make run` and `make test`. Both run `make setup` first.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.setup-stamp
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
PACKAGES := cell gateways jobs alarms mockplc web

.PHONY: setup run test lint typecheck contracts pytest bench docs clean system-packages

setup: $(STAMP) system-packages

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

# Debian packages the tests use: Chromium for the browser tests, mbpoll as an independent
# Modbus client. Installed only when missing, so a second `make setup` does nothing.
system-packages:
	@missing=""; \
	command -v chromium >/dev/null || missing="$$missing chromium"; \
	command -v mbpoll >/dev/null || missing="$$missing mbpoll"; \
	if [ -n "$$missing" ]; then \
		echo "installing Debian packages:$$missing"; \
		$(SUDO) apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends $$missing; \
	fi

run: setup
	$(BIN)/cell run --sim

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: setup
	$(BIN)/mypy

contracts: setup
	$(BIN)/lint-imports

pytest: setup
	$(BIN)/pytest -q

test: lint typecheck contracts pytest

bench: setup
	$(BIN)/python -m bench
	$(BIN)/python -m bench.console_latency

docs: setup
	$(BIN)/cell docs authority --write docs/architecture.md

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache .cell-sim
