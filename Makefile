# hairfield: two commands on a fresh machine.
#   make demo   build .venv (Python from .python-version), install, run the default scene
#   make test   same environment, then the whole test suite
# (the versions installed are those in constraints.txt; `make constraints` refreshes them)
SHELL := /bin/bash
PYVER := $(shell cat .python-version)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_STAMP := $(VENV)/.installed-demo
OUT ?= out/demo
PYTEST_ARGS ?=

# The interpreter that .python-version selects: pyenv when present, else pythonX.Y on PATH.
find_python = $(shell (command -v pyenv >/dev/null 2>&1 && pyenv which python 2>/dev/null) \
	|| command -v python$(PYVER) 2>/dev/null || command -v python3 2>/dev/null)

.PHONY: demo test venv clean check lint bench constraints

venv: $(STAMP)

# The interpreter check and the venv, shared by both stamps.
define make_venv
	@py="$(find_python)"; \
	if [ -z "$$py" ]; then echo "error: no Python $(PYVER) found (install it, e.g. 'pyenv install $(PYVER)')" >&2; exit 2; fi; \
	ver=$$("$$py" -c 'import sys; print("%d.%d" % sys.version_info[:2])'); \
	if [ "$$ver" != "$(PYVER)" ]; then echo "error: $$py is Python $$ver, .python-version asks for $(PYVER)" >&2; exit 2; fi; \
	if [ ! -x $(PY) ]; then echo "creating $(VENV) with $$py ($$ver)"; "$$py" -m venv $(VENV); fi
	$(PY) -m pip install --quiet --upgrade pip
endef

# make test (and lint, bench, ...): every extra (fem, dev, usd, dist, viz)
$(STAMP): pyproject.toml .python-version constraints.txt
	$(make_venv)
	$(PY) -m pip install --quiet -e ".[fem,dev,usd,dist,viz]" -c constraints.txt
	@touch $(STAMP) $(DEMO_STAMP)

# make demo: only what the default run needs (the FEM check: fem); a venv made by
# `make test` already has it
$(DEMO_STAMP): pyproject.toml .python-version constraints.txt
	$(make_venv)
	@if [ -f $(STAMP) ] && [ $(STAMP) -nt pyproject.toml ] && [ $(STAMP) -nt constraints.txt ]; then :; \
	else $(PY) -m pip install --quiet -e ".[fem]" -c constraints.txt; fi
	@touch $(DEMO_STAMP)

# The newest versions the registry serves, written to constraints.txt; run `make test` next
# and commit both only if it passes.
constraints: $(STAMP)
	$(PY) -m pip install --quiet --upgrade --upgrade-strategy eager -e ".[fem,dev,usd,dist,viz]"
	@{ sed -n '/^#/p' constraints.txt; $(PY) -m pip freeze --exclude-editable | grep -v '^setuptools=='; } > constraints.txt.new
	@mv constraints.txt.new constraints.txt
	@touch $(STAMP)

demo: $(DEMO_STAMP)
	$(VENV)/bin/hairfield run -o $(OUT)

test: $(STAMP)
	$(PY) -m pytest $(PYTEST_ARGS)

check: $(STAMP)
	$(VENV)/bin/hairfield check hairfield/scenes/tress.toml

lint: $(STAMP)
	$(VENV)/bin/ruff check hairfield tests validation
	$(VENV)/bin/mypy
	$(VENV)/bin/lint-imports

bench: $(STAMP)
	$(PY) validation/bench_rod.py

clean:
	rm -rf $(VENV) out .pytest_cache
