# The two commands of the README: `make up` and `make test`. Both bootstrap .venv first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: up run test lint tools bench lock clean chromium

# The C file too: an editable install builds the tick kernel in place, once.
$(STAMP): pyproject.toml setup.py requirements.lock server/control/_tick_kernel.c
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -r requirements.lock
	$(BIN)/pip install --quiet --no-deps -e .
	touch $(STAMP)

# The whole local deployment: controller (MuJoCo) + REST API; prints the URLs and the token.
up: $(STAMP)
	$(BIN)/pds up

# A headless simulation of the example task under a push, written to runs/demo/.
run: $(STAMP)
	$(BIN)/pds sim examples/tasks/linear_rotational.yaml \
		--perturbation examples/perturbations/push_then_release.yaml \
		--seconds 10 --out runs/demo

# docker-compose, for the static checks of docker/ (tests/docker), in a venv of its own: its
# pins (PyYAML<6, jsonschema<4) conflict with the project's lock. docker/tools.in says why.
TOOLS := $(VENV)/tools
TOOLS_STAMP := $(TOOLS)/.installed
$(TOOLS_STAMP): docker/tools.lock docker/tools-build-constraints.txt
	rm -rf $(TOOLS)
	$(PYTHON) -m venv $(TOOLS)
	PIP_CONSTRAINT=$(CURDIR)/docker/tools-build-constraints.txt \
		$(TOOLS)/bin/pip install --quiet --no-deps -r docker/tools.lock
	touch $(TOOLS_STAMP)

tools: $(TOOLS_STAMP)

# The dashboard's browser tests drive Debian's Chromium: installed when missing if this is root
# with apt-get (a CI machine, a container); otherwise the tests skip and this says how to get it.
chromium:
	@if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then \
		true; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		echo "make: installing chromium for the browser tests (apt-get)"; \
		apt-get update -qq && apt-get install -y -qq chromium >/dev/null; \
	else \
		echo "make: no chromium: the dashboard's browser tests will skip (sudo apt-get install chromium)"; \
	fi

test: $(STAMP) $(TOOLS_STAMP) chromium lint
	$(BIN)/pytest

# mypy cannot follow the editable install's mapping of top-level folders onto pds.*, so it
# checks a tree of symlinks laid out as the installed package is. lint-imports checks the layer
# contracts of pyproject.toml in the same tree (as tests/test_import_contracts.py does), so the
# folders are checked, however pds is installed; it prints the summary, or the broken contracts.
TYPECHECK := $(VENV)/typecheck
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	rm -rf $(TYPECHECK) && mkdir -p $(TYPECHECK)/pds
	for pkg in protocol server sim_backend clients web; do ln -s $(CURDIR)/$$pkg $(TYPECHECK)/pds/$$pkg; done
	cd $(TYPECHECK) && $(CURDIR)/$(BIN)/mypy --config-file $(CURDIR)/pyproject.toml -p pds
	cd $(TYPECHECK) && out=$$($(CURDIR)/$(BIN)/lint-imports --no-cache --no-logo $(CURDIR)/pyproject.toml) \
		&& echo "$$out" | grep '^Contracts:' || { echo "$$out"; exit 1; }

bench: $(STAMP)
	$(BIN)/pds bench tick --record docs/benchmarks.md

# Regenerate the lock file from pyproject.toml (needs network access to the package index).
lock:
	$(PYTHON) -m pip install --quiet uv
	$(PYTHON) -m uv pip compile pyproject.toml --extra dev --python-version 3.11 -o requirements.lock
	$(PYTHON) -m uv pip compile docker/tools.in --python-version 3.11 \
		--build-constraints docker/tools-build-constraints.txt -o docker/tools.lock

clean:
	rm -rf $(VENV)
