# craft: two commands on a fresh machine.
#   make demo   create .venv, install, run the quickstart recipe end to end
#   make test   create .venv, install, run the test suite (in parallel, pytest-xdist)
VENV ?= .venv
PY := $(VENV)/bin/python
export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE := 1

.PHONY: setup demo test bench lint clean results

setup: $(VENV)/.installed

# torch first, pinned to the CPU build; the package's range admits it, so nothing else is pulled.
$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

demo: setup
	$(VENV)/bin/craft run recipes/quickstart.toml

# the suite on every core (at most 4: each worker holds torch and MuJoCo); `pytest tests/x.py`
# alone runs serially
test: setup
	$(PY) -m pytest -n auto --maxprocesses 4

# the measurement behind docs/results.md (about 8 h on 2 cores, 3 h of them the pretraining
# corpus and the bases; a killed run resumes: every finished stage is cached); the report's
# files go to docs/results/ and its report.md below docs/results.md's preamble
results: setup
	$(VENV)/bin/craft run recipes/pretrained_cpu.toml --out docs/results
	$(PY) tools/results_doc.py docs/results docs/results.md

bench: setup
	$(PY) benchmarks/control_step.py

# ruff, and mypy over stages/, craft_cli/, benchmarks/ and tools/ ([tool.mypy] in pyproject.toml)
lint: setup
	$(VENV)/bin/ruff check craft_cli stages tests benchmarks tools
	$(VENV)/bin/mypy

clean:
	rm -rf .craft
