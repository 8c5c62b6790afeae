# The two set-up commands of the README: `make demo` (main job) and `make test` (tests).
# Both create .venv on first use and install the pinned dependencies into it.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl
export OMP_WAIT_POLICY ?= PASSIVE

$(BIN)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, pinned: the CPU wheel; the package's own torch range then installs nothing more.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[agents,test,ray,stats]'
	touch $@

install: $(BIN)/.installed

test: install
	$(BIN)/python -m pytest -q -x -p no:cacheprovider

demo: install
	$(BIN)/ood-suite list
	$(BIN)/ood-eval --agent dreamsac random --env OOD/ReacherHard-Train-v0 OOD/ReacherHard-UnseenView-v0 --budget smoke --seeds 0 1
	$(BIN)/ood-eval results

.PHONY: install test demo
