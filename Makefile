# Everything a user runs. `make test` and `make reproduce` set up .venv from nothing when it is missing.
PY       ?= python3.11
VENV     := .venv
BIN      := $(VENV)/bin
STAMP    := $(VENV)/.installed
METHOD   ?=
WORKERS  ?= 2
PROTOCOL ?= paper
YES      ?=
TORCH_INDEX ?=
TEST_WORKERS ?= auto
LOCAL    := results/local
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup test test-expensive lint reproduce quick report bench clean

setup: $(STAMP)

# torch first, pinned: the CPU build 2.13.0 (an unpinned torch would pull a multi-GB CUDA build). Where the
# package index serves its CUDA build (PyPI does), TORCH_INDEX=https://download.pytorch.org/whl/cpu takes the CPU one.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/pip install -q -e '.[dev,ray,tensorboard]'
	touch $(STAMP)

# One pytest process per core (pytest-xdist; TEST_WORKERS=0 runs them in this process).
test: $(STAMP)
	$(BIN)/pytest -q -n $(TEST_WORKERS)

test-expensive: $(STAMP)
	$(BIN)/pytest -q -m expensive

lint: $(STAMP)
	$(BIN)/ruff check envs methods protocols report tests
	$(BIN)/ruff format --check envs methods protocols report tests
	$(BIN)/mypy envs methods protocols report tests

# A run on this machine goes to results/local/NAME (git ignores it), never into a committed store; its report
# sets the committed results/NAME beside it where there is one. `tatd run` prints its cost and the Ray command
# first, and starts an estimate beyond 2 h here only with YES=1. When some trials fail (exit 1) the report is
# still built from what finished, listing them, and make then fails; bad input or a refused estimate (exit 2)
# stops before the report. `tatd probe film` renders the TATD-HER policy's frames into the store first (the
# report only reads stores; without a renderer the report says so).
run_and_report = rc=0; \
	$(BIN)/tatd run protocols/$(1).toml --workers $(WORKERS) --out $(LOCAL)/$(1) \
	  $(if $(METHOD),--methods $(METHOD)) $(if $(YES),--yes) || rc=$$?; \
	test $$rc -gt 1 || $(BIN)/tatd probe film $(LOCAL)/$(1) || true; \
	test $$rc -gt 1 || $(BIN)/tatd report $(LOCAL)/$(1) \
	  $(if $(wildcard results/$(1)/*/seed-*/trial.json),--reference results/$(1)) || rc=$$?; \
	exit $$rc

# The paper's full table: 172 CPU-hours, ~86 h on 2 cores, so sized for a cluster (README, "Scaling out");
# PROTOCOL=paper_working for the working DDPG setting.
reproduce: $(STAMP)
	@$(call run_and_report,$(PROTOCOL))

# 15 minutes on 2 cores; `make quick METHOD=her` runs one method.
quick: $(STAMP)
	@$(call run_and_report,quick)

report: $(STAMP)
	@for d in results/*/ $(LOCAL)/*/; do \
	  ls $$d*/seed-*/trial.json >/dev/null 2>&1 || continue; ref=; \
	  case $$d in $(LOCAL)/*) r=results/$$(basename $$d); ls $$r/*/seed-*/trial.json >/dev/null 2>&1 && ref="--reference $$r"; \
	    $(BIN)/tatd probe film "$$d" || true;; esac; \
	  $(BIN)/tatd report "$$d" $$ref || exit 1; \
	done

bench: $(STAMP)
	$(BIN)/tatd bench env
	$(BIN)/tatd bench train

clean:
	rm -rf $(VENV) *.egg-info .mypy_cache .ruff_cache .pytest_cache
