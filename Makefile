# The two commands of the README:
#   make demo   create the environment (first time) and run the main job on the built-in default
#   make test   create the environment (first time) and run the whole test suite
VENV ?= .venv
STAMP := $(VENV)/.ahs-installed

.PHONY: setup demo test clean

$(STAMP): pyproject.toml scripts/setup.sh
	VENV=$(VENV) bash scripts/setup.sh
	touch $@

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/ahs run experiments/quickstart.toml

# Two test processes (pytest-xdist), each test file in one of them (module fixtures are
# built once); PYTEST_WORKERS=0 runs everything in this process.
PYTEST_WORKERS ?= 2

test: $(STAMP)
	$(VENV)/bin/python -m pytest $(if $(filter 0,$(PYTEST_WORKERS)),,-n $(PYTEST_WORKERS) --dist loadfile)

clean:
	rm -rf $(VENV) outputs .pytest_cache
