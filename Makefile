# Everything a user runs. `make test` and `make reproduce` set up .venv from nothing when it is missing.
PY       ?= python3.11
VENV     := .venv
BIN      := $(VENV)/bin
STAMP    := $(VENV)/.installed
METHOD   ?=
WORKERS  ?= 2
PROTOCOL ?= paper
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup test test-expensive lint reproduce quick report bench clean

setup: $(STAMP)

# torch first, pinned: the CPU build 2.13.0 (an unpinned torch would pull a multi-GB CUDA build).
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,ray]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/pytest -q

test-expensive: $(STAMP)
	$(BIN)/pytest -q -m expensive

lint: $(STAMP)
	$(BIN)/ruff check envs methods protocols report tests
	$(BIN)/ruff format --check envs methods protocols report tests
	$(BIN)/mypy envs methods protocols report

# The paper's full table (sized for a cluster: see README, "Scaling out"); PROTOCOL=paper_working for the
# working DDPG setting.
reproduce: $(STAMP)
	$(BIN)/tatd run protocols/$(PROTOCOL).toml --workers $(WORKERS) --out results/$(PROTOCOL)
	$(BIN)/tatd report results/$(PROTOCOL)

# 15 minutes on 2 cores; `make quick METHOD=her` runs one method.
quick: $(STAMP)
	$(BIN)/tatd run protocols/quick.toml --workers $(WORKERS) --out results/quick $(if $(METHOD),--methods $(METHOD))
	$(BIN)/tatd report results/quick

report: $(STAMP)
	@for d in results/*/; do \
	  if ls $$d*/seed-*/trial.json >/dev/null 2>&1; then $(BIN)/tatd report "$$d" || exit 1; fi; \
	done

bench: $(STAMP)
	$(BIN)/tatd bench env
	$(BIN)/tatd bench train

clean:
	rm -rf $(VENV) *.egg-info .mypy_cache .ruff_cache .pytest_cache
