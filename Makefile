# avi-orch: `make pipeline` and `make test` work as the first command on a fresh clone.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STORE  ?= artifacts
TASK   ?= jobs/nine_rooms.toml
WORKERS ?=

# Budgets of `make experiments` (small by default; the paper used 10 seeds, 30 rounds, 200 iterations).
EXP_SEEDS      ?= 0-1
EXP_ROUNDS     ?= 4
EXP_ITERATIONS ?= 100
EXP_OUT        ?= $(STORE)/reports

.PHONY: install pipeline test lint typecheck wheel-check examples bench experiments clean-store

install: $(VENV)/.installed

# torch first, pinned: that spelling takes the CPU wheel on this disk (any other pulls a CUDA build).
$(VENV)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev,distributed,s3]'
	touch $@

# Ends by printing the run's evaluations table (read back from the store: open_store('$(STORE)').table('evaluations')).
pipeline: install
	$(BIN)/avi-orch run $(TASK) --store $(STORE) $(if $(WORKERS),--workers $(WORKERS))

test: install
	$(BIN)/pytest

lint: install
	$(BIN)/ruff check .

# the public API (avi_orch.api, task, tables, ...; the files are listed in pyproject.toml's [tool.mypy])
typecheck: install
	$(BIN)/mypy

# the built wheel installs into a fresh virtualenv and runs `avi-orch check`
wheel-check: install
	bash bench/wheel_check.sh

# the Python API end to end (examples/quickstart.py: task, run, curve, policy, video; under examples/out/),
# then the out-of-tree plug-in of examples/corridor_plugin (a family and a learner) installed, checked
# and run, and uninstalled again
examples: install
	$(BIN)/python examples/quickstart.py
	$(BIN)/pip install --quiet --no-deps -e examples/corridor_plugin
	rm -rf examples/out/plugin-store
	$(BIN)/avi-orch check examples/corridor_plugin/corridor.toml && \
	  $(BIN)/avi-orch run examples/corridor_plugin/corridor.toml --store examples/out/plugin-store; \
	  status=$$?; $(BIN)/pip uninstall --quiet -y avi-orch-corridor; exit $$status

bench: install
	$(BIN)/python bench/rooms_bench.py --store $(STORE)/bench

# PAPER=1: the paper's scale (10 seeds, 30 rounds, 200 iterations; hours, resumable).
experiments: install
	$(BIN)/python bench/experiments.py --store $(STORE) --out $(EXP_OUT) --seeds $(EXP_SEEDS) \
		--rounds $(EXP_ROUNDS) --iterations $(EXP_ITERATIONS) $(if $(PAPER),--paper)

clean-store:
	rm -rf $(STORE)/catalog.sqlite* $(STORE)/objects $(STORE)/runs $(STORE)/tmp $(STORE)/quarantine
