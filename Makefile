# ltbench: two commands set everything up. `make demo` runs the main job; `make test` the suite.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: install demo test soak lint clean sysdeps

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -c constraints.txt -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/ltbench demo --out demo_out

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

sysdeps:
	bash .ci/system-deps

test: $(STAMP) sysdeps lint
	$(BIN)/pytest -n 2 -q

soak: $(STAMP)
	$(BIN)/ltbench soak --steps 100000

clean:
	rm -rf $(VENV) demo_out .pytest_cache .mypy_cache .ruff_cache
