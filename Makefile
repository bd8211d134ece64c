# Two commands on a fresh machine: `make run` and `make test`. Both run `make setup` first.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.setup-stamp
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
PACKAGES := cell gateways jobs alarms mockplc web

.PHONY: setup run test lint typecheck contracts pytest bench docs clean system-packages

setup: $(STAMP) system-packages nodesets node-opcua users

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

# As root (systemd installs, CI), one Unix user per service; idempotent, silent when present.
.PHONY: users
users: $(STAMP)
	@if [ "$$(id -u)" = 0 ]; then $(BIN)/cell setup users >/dev/null; fi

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

# The OPC UA companion NodeSets the MES gateway imports (DI, IA, Machinery, ISA-95 Job Control,
# Machinery Jobs), from the pinned npm package `node-opcua-nodesets`; only those five XML files
# are kept, under share/nodesets (not in git). The stamp names the version, so a bump refetches.
NODESETS_VERSION := 2.182.0
NODESETS_SHA1 := 862295dd5005f6117f4b70c391100ae32247b973
NODESETS_DIR := share/nodesets
NODESETS_STAMP := $(NODESETS_DIR)/.stamp-$(NODESETS_VERSION)
NODESETS_FILES := Opc.Ua.Di.NodeSet2.xml Opc.Ua.IA.NodeSet2.xml Opc.Ua.Machinery.NodeSet2.xml \
	opc.ua.isa95-jobcontrol.nodeset2.xml Opc.Ua.Machinery.Jobs.Nodeset2.xml

.PHONY: nodesets
nodesets:
	@for f in $(NODESETS_FILES); do test -f $(NODESETS_DIR)/$$f || rm -f $(NODESETS_STAMP); done
	@$(MAKE) -s --no-print-directory $(NODESETS_STAMP)

$(NODESETS_STAMP):
	@set -euo pipefail; tmp=$$(mktemp -d); trap 'rm -rf "$$tmp"' EXIT; \
	echo "fetching node-opcua-nodesets@$(NODESETS_VERSION)"; \
	(cd "$$tmp" && npm pack --silent node-opcua-nodesets@$(NODESETS_VERSION) >/dev/null); \
	echo "$(NODESETS_SHA1)  $$tmp/node-opcua-nodesets-$(NODESETS_VERSION).tgz" | sha1sum --check --quiet; \
	tar -xzf "$$tmp/node-opcua-nodesets-$(NODESETS_VERSION).tgz" -C "$$tmp" \
		$(addprefix package/nodesets/,$(NODESETS_FILES)); \
	mkdir -p $(NODESETS_DIR); rm -f $(NODESETS_DIR)/.stamp-*; \
	cp $(addprefix "$$tmp"/package/nodesets/,$(NODESETS_FILES)) $(NODESETS_DIR)/; \
	touch $@

# An independent OPC UA client for the MES gateway's tests: node-opcua-client at the version and
# integrity hashes of tests/gateways/mes/node/package-lock.json (`npm ci`), under share/node-opcua
# (not in git); installed only when missing or when the lock file changes.
NODE_OPCUA_DIR := share/node-opcua
NODE_OPCUA_LOCK := tests/gateways/mes/node/package-lock.json

.PHONY: node-opcua
node-opcua: $(NODE_OPCUA_DIR)/.stamp

$(NODE_OPCUA_DIR)/.stamp: $(NODE_OPCUA_LOCK) tests/gateways/mes/node/package.json
	@echo "installing node-opcua-client (tests) into $(NODE_OPCUA_DIR)"
	@mkdir -p $(NODE_OPCUA_DIR)
	@cp tests/gateways/mes/node/package.json $(NODE_OPCUA_LOCK) $(NODE_OPCUA_DIR)/
	@cd $(NODE_OPCUA_DIR) && npm ci --silent --no-audit --no-fund --ignore-scripts
	@touch $@

run: setup
	$(BIN)/cell run --sim

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: setup
	$(BIN)/mypy

contracts: setup
	$(BIN)/lint-imports

# The slowest tests are listed at the end, so a run that grows too long says where. The tests
# that run long on cells of their own run beside the rest, in a pytest of their own with its own
# temporary folder, so the two cores stay busy; both pytests must pass. The lease test mostly
# waits (a job in 30 s cycles held for a minute: 150 s of sleeping); the drill library (`cell
# drill run --all`, about 2 minutes) leaves its report in build/drill-report/; the crash loop,
# the alarm end-to-end tests, the PLC fuzzer and the abandoned MES clients take 4 to 5 minutes;
# the drives' tests against cells of their own, the safety fault kinds and the MES method fuzzer
# another 6 or so (the rest had grown to 35 minutes alone).
WAIT_TESTS := tests/cell/approval/test_lease_lifetime_live.py tests/drills/test_library.py \
	tests/cell/test_crash_loop.py tests/alarms/test_end_to_end.py \
	tests/gateways/plc/test_fuzz_plc.py tests/gateways/mes/test_abandoned_clients.py \
	tests/gateways/canopen tests/cell/approval/test_drives_live.py \
	tests/jobs/test_drive_hold_live.py tests/web/test_drives_live.py \
	tests/alarms/test_drive_end_to_end.py tests/gateways/mes/test_drive_components_cell.py \
	tests/cell/test_fault_kinds.py tests/gateways/mes/test_fuzz_methods.py
pytest: setup
	@tmp=$$(mktemp -d); 	$(BIN)/pytest -q -p no:cacheprovider --durations=10 --basetemp="$$tmp/pytest" $(WAIT_TESTS) 		> "$$tmp/beside.log" 2>&1 & beside=$$!; 	$(BIN)/pytest -q --durations=25 $(addprefix --ignore=,$(WAIT_TESTS)); rest=$$?; 	wait $$beside; waited=$$?; 	echo "--- $(WAIT_TESTS), run beside the rest:"; cat "$$tmp/beside.log"; rm -rf "$$tmp"; 	test $$rest = 0 && test $$waited = 0

test: lint typecheck contracts pytest

bench: setup
	$(BIN)/python -m bench
	$(BIN)/python -m bench.console_latency
	$(BIN)/python -m bench.plc_opcua
	$(BIN)/python -m bench.mes_store
	$(BIN)/python -m bench.fail_closed
	$(BIN)/python -m bench.confinement
	$(BIN)/python -m bench.drills
	$(BIN)/python -m bench.canopen
	$(BIN)/python -m bench.drive_alarms

docs: setup
	$(BIN)/cell docs authority --write docs/architecture.md
	$(BIN)/cell drill reference --write docs/drills.md

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache .cell-sim
