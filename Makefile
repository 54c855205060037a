# The README's commands. `make train` and `make test` create .venv and install on first use;
# afterwards they reinstall only when requirements.txt, setup.cfg or pyproject.toml change.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# One BLAS/torch thread: small linear algebra on few cores is much faster that way.
export OMP_NUM_THREADS ?= 1
export OPENBLAS_NUM_THREADS ?= 1
export MKL_NUM_THREADS ?= 1

.PHONY: install train test test-slow lint bench headline headline-status report clean

install: $(STAMP)

$(STAMP): requirements.txt setup.cfg pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet -e ".[mujoco,dev,compare,ray]"
	$(PY) -m pip check
	touch $(STAMP)

# PETS on the lecture's swing-up: 600 env steps (3 episodes), then 2 evaluation episodes.
train: $(STAMP)
	$(PY) scripts/train.py --algo pets --env mbrl/PendulumSwingUp-v0 --total-timesteps 600 \
		--eval-freq 0 --eval-episodes 2 --seed 0 --tensorboard-log runs --json-summary runs/last_summary.json

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

lint: $(STAMP)
	$(VENV)/bin/ruff check mbrl_agents envs scripts tests
	$(VENV)/bin/mypy mbrl_agents envs

bench: $(STAMP)
	$(PY) scripts/bench.py

# The headline sweep: every results folder's sweep.yml, run into that folder (finished runs are
# skipped, killed ones resume from their checkpoints: run it again after an interruption), then
# the report. JOBS runs at a time (one core each). What is missing, and its time: make headline-status.
SWEEPS := $(wildcard results/*/sweep.yml)
JOBS ?= 2
headline: $(STAMP)
	@status=0; for f in $(SWEEPS); do \
		$(PY) scripts/compare.py run --config $$f --out $$(dirname $$f) --jobs $(JOBS) || status=1; \
	done; $(MAKE) report; exit $$status

# Where the headline sweep stands: every folder's runs that are not done (running, stopped with a
# checkpoint to resume from, pending) and the training time they still need. Reads only.
headline-status: $(STAMP)
	@for f in $(SWEEPS); do echo "== $$(dirname $$f)"; \
		$(PY) scripts/compare.py status --brief --config $$f --out $$(dirname $$f) || exit 1; echo; \
	done

# The README's headline: one table, the score statistics and one figure per env, from the JSON
# summaries of every results folder with a sweep.yml but the references' (results/headline, and
# the README's results:headline block).
report: $(STAMP)
	$(PY) scripts/compare.py report $(filter-out results/oracle,$(patsubst %/sweep.yml,%,$(SWEEPS))) \
		--out results/headline --readme README.md

clean:
	rm -rf $(VENV) runs .pytest_cache
