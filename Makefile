# hmlib: replication bundle of HeteroMorpheus (Hao et al.). `make help` lists the targets.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
PROFILE ?= cpu
WORKERS ?= 2
THREADS ?= 2
NB      ?=
NB_ONLY := $(if $(NB),--only $(NB))
ROBOTS  ?=
ROBOTS_OPT := $(if $(ROBOTS),--robots $(ROBOTS))
EXECUTOR ?= local
DEVICE   ?= cpu
RERUN    ?=
FROM_POLICY ?=
SLURM_ARGS ?=
SWEEP    := $(PY) -m hmlib sweep --profile $(PROFILE) --workers $(WORKERS) --executor $(EXECUTOR) --device $(DEVICE) $(if $(filter-out 0 no false,$(RERUN)),--rerun) $(if $(filter-out 0 no false,$(FROM_POLICY)),--from-policy) $(ROBOTS_OPT) $(SLURM_ARGS)
export OMP_NUM_THREADS ?= $(THREADS)
export HMLIB_THREADS ?= $(THREADS)

.DEFAULT_GOAL := help
.PHONY: help setup test smoke reproduce plan submit status figures fidelity clean

help: ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-10s %s\n", $$1, $$2}'
	@echo "  variables: PROFILE=$(PROFILE) (smoke|quick|cpu|paper; cpu = the paper's iteration, 100 iterations; quick = reduced)"
	@echo "             WORKERS=$(WORKERS)  THREADS=$(THREADS)  NB=(one notebook, e.g. 01)  ROBOTS=(paper|hmlib; default: paper where the task has it)"
	@echo "             EXECUTOR=$(EXECUTOR) (local|slurm|submitit-local)  DEVICE=$(DEVICE) (cpu|cuda)  RERUN=1 (start complete runs over)"
	@echo "             FROM_POLICY=1 (continue part-trained runs without checkpoints from their committed policy files)"
	@echo "             SLURM_ARGS='--partition P --time HH:MM:SS --cpus N --gpus N --mem 16G --account A --qos Q --slurm KEY=VALUE'"

$(VENV)/.installed: environment.txt pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet -r environment.txt
	$(VENV)/bin/pip install --quiet --no-build-isolation --no-deps -e .
	$(PY) -m ipykernel install --sys-prefix --name python3 >/dev/null
	touch $@

setup: $(VENV)/.installed ## create .venv from environment.txt and install hmlib into it, editable (once)

test: setup ## run the test suite (fails when no test ran)
	$(PY) -m pytest -q tests

smoke: setup ## the whole chain at the smoke profile (minutes); same variables as reproduce
	$(MAKE) reproduce PROFILE=smoke

reproduce: setup ## print the plan, run what the results lack at PROFILE (EXECUTOR, DEVICE, ROBOTS), then every notebook and figure
	$(SWEEP)
	$(PY) -m hmlib notebooks --profile $(PROFILE) --run $(NB_ONLY) $(ROBOTS_OPT)
	$(PY) -m hmlib fidelity --all
	$(PY) -m hmlib readme

plan: setup ## print what reproduce would run and its estimated hours, run nothing
	$(SWEEP) --dry-run

submit: setup ## EXECUTOR=slurm: submit the jobs and return (ids printed); then make status, make figures
	$(SWEEP) --detach

status: setup ## per chain: done / running / failed (with its log) / not started
	$(PY) -m hmlib sweep --profile $(PROFILE) --status $(ROBOTS_OPT)

figures: setup ## regenerate every figure, table and README's results block from results/ only (no training); NB=01 for one notebook
	$(PY) -m hmlib notebooks --profile $(PROFILE) $(NB_ONLY) $(ROBOTS_OPT)
	$(PY) -m hmlib fidelity --all
	$(PY) -m hmlib readme

fidelity: setup ## only the runs and their ablations per iteration against the paper (figures/fidelity_*; hmlib/fidelity.py lists them)
	$(PY) -m hmlib fidelity --all

clean: ## remove caches (keeps results/, figures/, executed notebooks and checkpoints/)
	rm -rf .pytest_cache
	find . -path ./.venv -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +
