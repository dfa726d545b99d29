# ltbench: two commands set everything up. `make demo` runs the main job; `make test` the suite.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: install demo test soak board lint clean sysdeps

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -c constraints.txt -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/ltbench demo --out demo_out

# mypy reads the tree as it installs: ltbench with the plugin folders under it
# (pyproject's package-dir), as links in build/lint (the editable install's
# import hook is nothing mypy can follow).
lint: $(STAMP)
	$(BIN)/ruff check .
	rm -rf build/lint && mkdir -p build/lint/ltbench
	for f in ltbench/*; do ln -s "$(CURDIR)/$$f" build/lint/ltbench/; done
	for p in envs baselines robottt leaderboard; do ln -s "$(CURDIR)/$$p" build/lint/ltbench/$$p; done
	cd build/lint && $(CURDIR)/$(BIN)/mypy --config-file $(CURDIR)/pyproject.toml

sysdeps:
	bash .ci/system-deps

test: $(STAMP) sysdeps lint
	$(BIN)/pytest -n 2 -q

soak: $(STAMP)
	$(BIN)/ltbench soak --steps 100000

# The committed board (leaderboard/entries): ltbench's baselines from their
# tiny Relay checkpoints, in the sandbox, and the in-process references, on
# Relay with the default plan otherwise (public seeds, so unofficial).
BOARD_SUBMISSIONS := single_step_tiny history_tiny gdn_tiny_L4 gdn_tiny_L16 gdn_tiny_L64 \
	robottt_tiny_L4 robottt_tiny_L16 robottt_tiny_L64
board: $(STAMP)
	$(BIN)/ltbench leaderboard reference expert --tasks Relay-v0
	$(BIN)/ltbench leaderboard reference random --tasks Relay-v0
	$(BIN)/ltbench leaderboard reference leaderboard/reference_weights/oracle_stage_tiny_relay.safetensors \
		--name "stage oracle (tiny, Relay; observes the stage)" --tasks Relay-v0
	$(BIN)/ltbench submit $(addprefix leaderboard/examples/,$(BOARD_SUBMISSIONS)) --tasks Relay-v0
	$(BIN)/ltbench leaderboard build --out board_site

clean:
	rm -rf $(VENV) demo_out board_site .pytest_cache .mypy_cache .ruff_cache
