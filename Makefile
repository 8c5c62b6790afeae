# The two set-up commands of the README: `make demo` (a trained agent and the OOD gap) and
# `make test` (tests).
# Both create .venv on first use and install the pinned dependencies into it.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl
export OMP_WAIT_POLICY ?= PASSIVE
# where torch comes from (README, "Set-up"): empty, pip's configured indexes (PyPI's Linux
# wheel is the CUDA build); e.g. https://download.pytorch.org/whl/cpu for CPU only
TORCH_INDEX ?=

$(BIN)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, pinned; the package's own torch range then installs nothing more.
	$(BIN)/pip install -q torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/pip install -q -e '.[agents,test,ray,stats]'
	touch $@

install: $(BIN)/.installed

test: install
	$(BIN)/python -m pytest -q -x -p no:cacheprovider

# The demo: the committed trained agent (agents/weights/, README "Pretrained weights") and
# the random agent, on WalkerWalk's Train env, a camera shift and a gravity shift: the same
# canonical episodes for both (protocol evaluate: no learning), then the stored results
# (--no-archive: the demo's own store, not mixed with the committed results/).
# DEMO_EPISODES per env keeps it to a few minutes on 2 cores (the leaderboard uses 10); as
# many parallel envs as episodes, so no env runs a discarded filler episode.
DEMO_WEIGHTS ?= agents/weights/walkerwalk-oracle-cpu-s0.pt
DEMO_ENVS ?= OOD/WalkerWalk-Train-v0 OOD/WalkerWalk-UnseenView-v0 OOD/WalkerWalk-UnseenGravity-v0
DEMO_EPISODES ?= 3
DEMO_RESULTS ?= runs/demo/results.sqlite
DEMO_EVAL = $(BIN)/ood-eval --protocol evaluate --env $(DEMO_ENVS) --budget cpu --seeds 0 \
	--results $(DEMO_RESULTS) --no-archive --set eval_episodes=$(DEMO_EPISODES) num_envs=$(DEMO_EPISODES)

# checked before the install, so a missing file fails in a second, not after it
demo-weights:
	@test -f '$(DEMO_WEIGHTS)' || { echo "make demo: no trained weights at $(DEMO_WEIGHTS)." \
	  "Export a finished DreamerV3 job with: python -m agents.dreamer.weights JOB_DIR" \
	  "$(DEMO_WEIGHTS) --command '...' --commit SHA (README, 'Pretrained weights')," \
	  "or give DEMO_WEIGHTS=PATH." >&2; exit 1; }

demo: demo-weights install
	$(BIN)/ood-suite list
	@echo "== evaluating $(DEMO_WEIGHTS) and the random agent: $(DEMO_EPISODES) episodes per env =="
	$(DEMO_EVAL) --agent pretrained --set weights=$(DEMO_WEIGHTS)
	$(DEMO_EVAL) --agent random
	@echo "== return per agent and env: mean ± std over $(DEMO_EPISODES) episodes; a shift's % of Train is the OOD gap =="
	$(BIN)/python scripts/demo_table.py $(DEMO_RESULTS) --weights $(DEMO_WEIGHTS)

# The whole pipeline at the smoke budget (pretrain -> adapt -> evaluate, learning included);
# --no-archive: every job runs here, none is taken from the committed results/smoke/.
demo-pipeline: install
	$(BIN)/ood-suite list
	$(BIN)/ood-eval --agent dreamsac random --env OOD/ReacherHard-Train-v0 OOD/ReacherHard-UnseenView-v0 --budget smoke --seeds 0 1 --no-archive
	$(BIN)/ood-eval results

.PHONY: install test demo demo-weights demo-pipeline
