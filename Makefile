# coexist — every install step lives here, so a fresh machine needs nothing by hand.
PY      ?= python3.11
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: install demo test bench lint proto clean fuzz browser

install: $(STAMP)

# Re-runs only when the project's dependencies change; `make install` twice does nothing the second time.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# torch first and pinned: the CPU build of 2.13.0 is a local file; nothing else may pull another.
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev,postgres,distributed]'
	touch $(STAMP)

demo: install
	$(BIN)/python -m service.demo

test: install browser
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# Headless Chromium and its driver for the console's browser tests (tests/ui): apt-get only when missing.
browser:
	@if [ ! -x /usr/bin/chromium ]; then \
		SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
		($$SUDO apt-get update && $$SUDO apt-get install -y chromium chromium-driver) \
		|| echo "make browser: could not install Chromium; the browser tests (tests/ui) will skip"; \
	fi

bench: install
	$(BIN)/python -m benchmarks.run

# Schemathesis against a running `coexist serve`, every route (tests/deploy/fuzz.py); the default
# size sends well over 2,000 requests, `make test` runs a small one.
FUZZ_EXAMPLES ?= 100
fuzz: install
	$(BIN)/python -m tests.deploy.fuzz --examples $(FUZZ_EXAMPLES)

lint: install
	$(BIN)/ruff check policy_store service trainer tests benchmarks
	$(BIN)/mypy

# Generated gRPC code is committed; this regenerates it byte for byte (tests/service/test_grpc.py
# checks). protoc writes `from coexist.v1 import ...`; the sed makes that a package import.
PROTO_OUT ?= service/grpc/_generated
proto: install
	mkdir -p $(PROTO_OUT)/coexist/v1
	$(BIN)/python -m grpc_tools.protoc -Iproto --python_out=$(PROTO_OUT) --grpc_python_out=$(PROTO_OUT) \
		--pyi_out=$(PROTO_OUT) proto/coexist/v1/inference.proto proto/coexist/v1/registry.proto
	sed -i 's/^from coexist\.v1 import/from service.grpc._generated.coexist.v1 import/' \
		$(PROTO_OUT)/coexist/v1/inference_pb2_grpc.py $(PROTO_OUT)/coexist/v1/registry_pb2_grpc.py
	touch $(PROTO_OUT)/__init__.py $(PROTO_OUT)/coexist/__init__.py $(PROTO_OUT)/coexist/v1/__init__.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache
