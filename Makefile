# Set-up and entry points. `make test` and `make run` create/reuse .venv themselves.
SHELL := /bin/bash
VENV ?= .venv
EXTRAS ?= dev,lerobot,gym,go2,ray,maniskill,libero
PY := $(VENV)/bin/python
PYTEST_ARGS ?=

# Python 3.12: python3.12 on PATH, else the newest 3.12 that pyenv knows.
PYTHON312 := $(shell if python3.12 -c 'import sys' >/dev/null 2>&1; then command -v python3.12; else v=$$(pyenv versions --bare 2>/dev/null | grep -E '^3\.12(\.[0-9]+)?$$' | tail -n 1); [ -n "$$v" ] && PYENV_VERSION=$$v pyenv which python 2>/dev/null; fi)

.PHONY: venv vulkan test test-fast run toy bench lint clean-venv

# The LeRobot plugin (plugins/lerobot_policy_crit_routed) is a second distribution: LeRobot imports
# policy plugins by distribution name, so stock lerobot-eval resolves policy type crit_routed.
PLUGIN := plugins/lerobot_policy_crit_routed

$(VENV)/.installed: pyproject.toml setup.py constraints.txt $(PLUGIN)/pyproject.toml
	@if [ -z "$(PYTHON312)" ]; then echo "error: Python 3.12 not found (install python3.12 or 'pyenv install 3.12')" >&2; exit 1; fi
	@[ -x "$(PY)" ] || "$(PYTHON312)" -m venv "$(VENV)"
	$(PY) -m pip install -q --upgrade pip wheel
	$(PY) -m pip install -c constraints.txt -e ".[$(EXTRAS)]" -e $(PLUGIN)
	$(PY) -m pip check
	@touch $@

venv: $(VENV)/.installed

# ManiSkill's Vulkan driver (Mesa 25 lavapipe, Debian 12, root or password-less sudo); where the
# script cannot run it says why once and the ManiSkill tests skip with that reason.
vulkan:
	@bash scripts/install_vulkan.sh || echo "make: no Vulkan driver installed (see above): the ManiSkill tests will skip" >&2

# The test command of the README: every test but ManiSkill's over TEST_WORKERS processes (pytest-xdist,
# work stealing: the long end-to-end runs spread over both cores), then the ManiSkill tests in one process
# (SAPIEN's Vulkan device breaks ParallelEnv workers forked after it). Fails on pytest exit 5 (no tests).
TEST_WORKERS ?= 2
test: venv vulkan
	@set -o pipefail; $(PY) -m pytest -m "not maniskill" -n $(TEST_WORKERS) --dist worksteal $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "error: pytest collected no tests" >&2; fi; \
	$(PY) -m pytest -m maniskill $(PYTEST_ARGS); rc2=$$?; \
	if [ $$rc -ne 0 ]; then exit $$rc; fi; if [ $$rc2 -eq 5 ]; then echo "error: no ManiSkill test collected" >&2; fi; exit $$rc2

test-fast: venv
	$(PY) -m pytest -m "not slow" $(PYTEST_ARGS)

# The main job of the README: the self-evolving loop on Go2 at quick scale (report in runs/go2/).
# OVERRIDES: Hydra overrides of a fresh run, e.g. OVERRIDES=env=stackcube
RECIPE ?= go2
RUN_DIR ?= runs/$(RECIPE)
OVERRIDES ?=
run: venv vulkan
	@if [ -f $(RUN_DIR)/state.json ]; then $(VENV)/bin/crit-evolve --run-dir $(RUN_DIR) --resume; \
	else $(VENV)/bin/crit-evolve --recipe $(RECIPE) --run-dir $(RUN_DIR) $(OVERRIDES); fi

# The information-density experiment (a few minutes).
toy: venv
	$(VENV)/bin/crit-toy-density --config recipes/toy_density/paper.yaml --output-dir runs/toy_density

# The performance benchmarks (timings and ratios; benchmarks/README.md has one section per script).
# The studies (studies/<name>/) are run by the commands in their READMEs, not here.
BENCHMARKS := scoring sampler transform two_stage failure_critic_step go2 maniskill libero_rollouts
bench: venv vulkan
	@set -e; for b in $(BENCHMARKS); do echo "== benchmarks/$$b.py"; \
	  if [ $$b = libero_rollouts ]; then MUJOCO_GL=egl $(PY) benchmarks/$$b.py; else $(PY) benchmarks/$$b.py; fi; done

lint: venv
	$(PY) -m ruff check torchrl_crit lerobot_ext tests benchmarks studies recipes plugins

clean-venv:
	rm -rf $(VENV)
