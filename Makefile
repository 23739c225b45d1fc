# Every target creates .venv and installs the package with its dev extra on first use (or when
# pyproject.toml changes), so a fresh clone needs only Python >= 3.11.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
comma  := ,
STAMP   = $(VENV)/.installed-$(subst $(comma),-,$(EXTRAS))

ALGO     ?= ta_mappo
SCENARIO ?= simple
SEEDS    ?= 3
ARGS     ?=
RUN      ?=
EPISODES ?= 100
# pip extras of the install; on an NVIDIA machine: make train EXTRAS=dev,gpu (CUDA 13 jax wheels)
EXTRAS   ?= dev

# JAX's persistent compilation cache lives in the repo's ignored .cache folder, so repeated runs
# (tests, benchmarks, training) don't recompile. tamarl_jax also sets the CPU XLA flag that MJX
# rollouts need on small CPUs (see tamarl_jax/_xla.py); it must be in place before jax is imported.
export JAX_COMPILATION_CACHE_DIR := $(CURDIR)/.cache/jax
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS := 0.5

.PHONY: install train eval test bench lint clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[$(EXTRAS)]'
	@touch $@

# Trains ALGO on SCENARIO with SEEDS seeds (preset sized for the device); ARGS adds any
# TrainConfig override, e.g. ARGS="--updates 100 --learner.actor-lr 3e-4 --env max_steps=300".
train: $(STAMP)
	$(BIN)/python -m tamarl_jax.train --algo $(ALGO) --scenario $(SCENARIO) --seeds $(SEEDS) $(ARGS)

# Deterministic evaluation of a run folder: make eval RUN=runs/ta_mappo-simple-... [EPISODES=100] [ARGS=--video]
eval: $(STAMP)
	@test -n "$(RUN)" || { echo "usage: make eval RUN=runs/<algo>-<scenario>-<time> [EPISODES=100]" >&2; exit 2; }
	$(BIN)/python -m tamarl_jax.train.eval $(RUN) --episodes $(EPISODES) $(ARGS)

# Two workers, each test file whole on one, heaviest first (tests/conftest.py): the suite is
# compile-bound, and a file's compiled fixtures are then built once.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder --durations=15 tests

bench: $(STAMP)
	$(BIN)/python benchmarks/topology.py $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf .cache .pytest_cache .ruff_cache
