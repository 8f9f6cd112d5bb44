# Set-up and everyday commands. `make run` and `make test` work on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# `make run PORT=8101 HOST=0.0.0.0` serves elsewhere.
PORT ?= 8000
HOST ?= 127.0.0.1

# Everything is installed by uv, pinned by the lock files requirements-*.txt (`make lock` writes
# them): -run.txt what serving needs, -test.txt that plus the test, lint and docs tools.
UV_VERSION := 0.13.15
UV := $(VENV)/.uv/bin/uv
# uv does not read pip's configuration: this gives it the same indexes and certificates as pip
UV_ENV := env $(shell $(PYTHON) scripts/uv_env.py)
LOCK_RUN := requirements-run.txt
LOCK_TEST := requirements-test.txt
PROJECT := pyproject.toml setup.py legibility/engines/_kernel.c

.PHONY: install install-run run test lint lock upgrade-check docs docs-serve reproduce bench clean

# Install what serving needs, migrate ./data/legibility.sqlite, create the demo studies (once),
# serve on $(HOST):$(PORT), one log line per request.
run: install-run
	$(VENV)/bin/legibility serve --demo --host $(HOST) --port $(PORT) --log-level info

$(UV):
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -qq --target $(VENV)/.uv uv==$(UV_VERSION)

# The project itself, editable, built with the locked setuptools (no unpinned build environment).
define install_project
	@echo "uv pip install -e . (the project, its compiled step loop built with the locked setuptools)"
	@$(UV_ENV) $(UV) pip install --quiet --python $(PY) --no-deps --no-build-isolation -e .
endef

$(VENV)/.installed-run: $(LOCK_RUN) $(PROJECT) | $(UV)
	@echo "uv pip install -r $(LOCK_RUN)"
	@$(UV_ENV) $(UV) pip install --quiet --compile-bytecode --python $(PY) -r $(LOCK_RUN)
	$(install_project)
	@echo "installed $(LOCK_RUN) and the project into $(VENV)"
	touch $@

# Exactly the lock: sync also removes what the lock does not name. --compile-bytecode: uv leaves
# the .pyc files out, and where PYTHONDONTWRITEBYTECODE is set (as here) every new process would
# compile ~2,300 modules again (~3.5 s of CPU for each `legibility` command a test starts).
$(VENV)/.installed-test: $(LOCK_TEST) $(PROJECT) | $(UV)
	@echo "uv pip sync $(LOCK_TEST)"
	@$(UV_ENV) $(UV) pip sync --quiet --compile-bytecode --python $(PY) $(LOCK_TEST)
	$(install_project)
	@echo "installed $(LOCK_TEST) and the project into $(VENV)"
	touch $@ $(VENV)/.installed-run

install-run: $(VENV)/.installed-run
install: $(VENV)/.installed-test

# Re-resolve the locks after a change to pyproject.toml, keeping every pin that still fits;
# `make lock UPGRADE=1` takes the newest releases pyproject.toml allows instead.
UV_COMPILE = $(UV_ENV) $(UV) pip compile --quiet --universal --fork-strategy fewest --python-version 3.11 \
	--custom-compile-command 'make lock' $(if $(UPGRADE),--upgrade)
lock: | $(UV)
	$(UV_COMPILE) pyproject.toml requirements/build.in --extra postgres --extra test --extra docs -o $(LOCK_TEST)
	$(UV_COMPILE) pyproject.toml requirements/build.in --extra postgres -c $(LOCK_TEST) -o $(LOCK_RUN)

# The newest releases pyproject.toml allows, in a scratch environment: lint and the tests there,
# naming every package that moved and what broke. The locks and .venv are left alone.
upgrade-check: | $(UV)
	@$(UV_ENV) UV=$(UV) scripts/upgrade_check.sh

# ruff, and the import contracts in pyproject.toml ([tool.importlinter]: one-way layers).
lint: install
	$(PY) -m ruff check .
	$(VENV)/bin/lint-imports --no-cache
	$(PY) -m mypy

# Installs what it can (the Python packages; Debian's chromium and caddy when run as root), runs
# everything, and ends with a plain list of what it skipped and the command that runs it.
test: install lint
	@{ command -v chromium && command -v caddy; } >/dev/null 2>&1 || [ "$$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1 || \
		{ echo "installing chromium and caddy from Debian for the browser and deployment tests..."; apt-get update -qq && \
		  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium caddy >/dev/null; }
	$(PY) -m pytest -n 2 --dist loadfile

# The documentation site (mkdocs.yml, docs/): built strictly (a broken link or a page missing from the
# nav fails), offline (no web fonts or external scripts), into site/; docs-serve reloads as you edit.
DOCS_PORT ?= 8001
docs: install
	$(VENV)/bin/mkdocs build --strict --site-dir site

docs-serve: install
	$(VENV)/bin/mkdocs serve --dev-addr 127.0.0.1:$(DOCS_PORT)

# The paper protocol: 5 environments x 4 algorithms x 100 sessions x 120 episodes, with the
# paper's shaped reward and the cost form side by side (Mann-Whitney against Q-L within each form).
reproduce: install
	rm -rf results/figures
	$(VENV)/bin/legibility simulate --env all --algorithm all --sessions 100 --episodes 120 \
		--seed 0 --shaping paper cost --out results --figures results/figures
	# the learned strategy against the per-step one, people reading as the method's goal inference (1.5, 0.05)
	$(VENV)/bin/legibility plan --env env1 --rationality 1.5 --lapse 0.05 --shaping cost \
		--every-step-budgets 1000 10000 --figure results/figures/plan_env1.png --json > results/plan_env1.json

bench: install
	$(PY) benchmarks/simulate.py
	$(PY) benchmarks/load.py
	$(PY) benchmarks/throughput.py
	$(PY) benchmarks/analysis.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache site
