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
export OMP_NUM_THREADS ?= $(THREADS)
export HMLIB_THREADS ?= $(THREADS)

.DEFAULT_GOAL := help
.PHONY: help setup test smoke reproduce figures clean

help: ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-10s %s\n", $$1, $$2}'
	@echo "  variables: PROFILE=$(PROFILE) (smoke|quick|cpu|paper; cpu = the paper's iteration, 100 iterations; quick = reduced)"
	@echo "             WORKERS=$(WORKERS)  THREADS=$(THREADS)  NB=(one notebook, e.g. 01)  ROBOTS=(paper|hmlib; default: paper where the task has it)"

$(VENV)/.installed: environment.txt
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet -r environment.txt
	$(PY) -m ipykernel install --sys-prefix --name python3 >/dev/null
	$(PY) -c "import site, pathlib; pathlib.Path(site.getsitepackages()[0], 'hmlib-project.pth').write_text('$(CURDIR)\n')"
	touch $@

setup: $(VENV)/.installed ## create .venv from environment.txt (once)

test: setup ## run the test suite (fails when no test ran)
	$(PY) -m pytest -q tests

smoke: setup ## the whole chain at the smoke profile (minutes)
	$(MAKE) reproduce PROFILE=smoke

reproduce: setup ## run the experiments at PROFILE, then every notebook (resumable: rerun to continue)
	$(PY) -m hmlib sweep --profile $(PROFILE) --workers $(WORKERS) $(ROBOTS_OPT)
	$(PY) -m hmlib notebooks --profile $(PROFILE) --run $(NB_ONLY) $(ROBOTS_OPT)

figures: setup ## regenerate every figure from results/ only (no training); NB=01 for one notebook
	$(PY) -m hmlib notebooks --profile $(PROFILE) $(NB_ONLY) $(ROBOTS_OPT)

clean: ## remove caches (keeps results/, figures/, executed notebooks and checkpoints/)
	rm -rf .pytest_cache
	find . -path ./.venv -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +
