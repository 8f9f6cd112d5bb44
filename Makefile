# Set-up and everyday commands. `make run` and `make test` work on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# `make run PORT=8101 HOST=0.0.0.0` serves elsewhere.
PORT ?= 8000
HOST ?= 127.0.0.1

.PHONY: install run test lint reproduce bench clean

# Install, migrate ./data/legibility.sqlite, create the demo studies (once), serve on $(HOST):$(PORT).
run: install
	$(VENV)/bin/legibility serve --demo --host $(HOST) --port $(PORT)

$(STAMP): pyproject.toml setup.py legibility/engines/_kernel.c
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

# ruff, and the import contracts in pyproject.toml ([tool.importlinter]: one-way layers).
lint: install
	$(PY) -m ruff check .
	$(VENV)/bin/lint-imports --no-cache
	$(PY) -m mypy

# Installs what it can (the Python packages; Debian's chromium when run as root), runs
# everything, and ends with a plain list of what it skipped and the command that runs it.
test: install lint
	@command -v chromium >/dev/null 2>&1 || [ "$$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1 || \
		{ echo "installing chromium from Debian for the browser tests..."; apt-get update -qq && \
		  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; }
	$(PY) -m pytest -n 2 --dist loadfile

# The paper protocol: 5 environments x 4 algorithms x 100 sessions x 120 episodes, with the
# paper's shaped reward and the cost form side by side (Mann-Whitney against Q-L within each form).
reproduce: install
	rm -rf results/figures
	$(VENV)/bin/legibility simulate --env all --algorithm all --sessions 100 --episodes 120 \
		--seed 0 --shaping paper cost --out results --figures results/figures
	# the learned strategy against the per-step one, people reading as DESIGN's inference (1.5, 0.05)
	$(VENV)/bin/legibility plan --env env1 --rationality 1.5 --lapse 0.05 --shaping cost \
		--every-step-budgets 1000 10000 --figure results/figures/plan_env1.png --json > results/plan_env1.json

bench: install
	$(PY) benchmarks/simulate.py
	$(PY) benchmarks/load.py
	$(PY) benchmarks/throughput.py
	$(PY) benchmarks/analysis.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
