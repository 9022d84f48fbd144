# coexist — every install step lives here, so a fresh machine needs nothing by hand.
PY      ?= python3.11
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: install demo test bench lint proto clean

install: $(STAMP)

# Re-runs only when the project's dependencies change; `make install` twice does nothing the second time.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# torch first and pinned: the CPU build of 2.13.0 is a local file; nothing else may pull another.
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev,postgres]'
	touch $(STAMP)

demo: install
	$(BIN)/python -m service.demo

test: install
	$(BIN)/python -m pytest $(PYTEST_ARGS)

bench: install
	$(BIN)/python -m benchmarks.run

lint: install
	$(BIN)/ruff check policy_store service trainer tests benchmarks
	$(BIN)/mypy

proto: install
	@echo "no protos yet"

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
