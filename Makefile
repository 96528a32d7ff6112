# Two commands do all set-up: `make train` and `make test` both bootstrap .venv
# (re-installed when pyproject.toml or constraints.txt change).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# test processes (pytest-xdist): the suite is mostly XLA compiles, which two
# processes overlap on a 2-core machine; TEST_WORKERS=0 runs it in this process
TEST_WORKERS ?= 2

.PHONY: train test venv bench clean

$(STAMP): pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip==25.3
	$(BIN)/pip install -q -c constraints.txt -e ".[sim,metaworld,test]"
	touch $(STAMP)

venv: $(STAMP)

train: $(STAMP)
	$(BIN)/python -m foda_jax.train

test: $(STAMP)
	$(BIN)/python -m pytest -x -n $(TEST_WORKERS) --dist loadfile

bench: $(STAMP)
	$(BIN)/python -m experiments.bench --quick

clean:
	rm -rf $(VENV)
