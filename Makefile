# coexist — every install step lives here, so a fresh machine needs nothing by hand.
PY      ?= python3.11
VENV    ?= .venv
BIN     := $(VENV)/bin
PYTEST_ARGS ?=
# Every package of every extra at an exact version, transitive ones included (`make lock`).
LOCK    := requirements.lock.txt
PIP     := $(BIN)/python -m pip --no-input
# Extras by role (pyproject.toml): the demo serves and plays episodes; the suite needs everything.
EXTRAS_all  := serve,compiled,train,postgres,distributed,dev
EXTRAS_demo := serve,compiled,train

.PHONY: install demo test bench lint lock proto clean fuzz browser deploy-test

install: $(VENV)/.installed-all

# Re-runs only when the dependencies or the lock change; `make install` twice does nothing the
# second time. Every package comes from the lock (-c); the venv's own pip is used as it is.
$(VENV)/.installed-%: pyproject.toml $(LOCK)
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	# torch first and alone: pip then takes the CPU build of 2.13.0 (a local file here); resolved
	# together with the rest, another build of it could be pulled.
	$(PIP) install --quiet -c $(LOCK) torch==2.13.0
	$(PIP) install --quiet -c $(LOCK) -e '.[$(EXTRAS_$*)]'
	touch $@

# Re-resolves every extra against the registry and rewrites the lock; the suite's tests/test_lock.py
# fails while pyproject.toml and the lock disagree. uv is the dev extra's, at its locked version.
lock:
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(PIP) install --quiet -c $(LOCK) uv
	$(BIN)/uv pip compile pyproject.toml --all-extras --python-version 3.11 \
		--python-platform x86_64-manylinux_2_28 --native-tls --quiet \
		--custom-compile-command 'make lock' -o $(LOCK)

demo: $(VENV)/.installed-demo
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

# The container deployment for real (tests/deploy/test_compose.py): a Docker engine (installed
# and started when absent; needs root), the image built from a clean clone of HEAD, compose up on
# loopback, calls through HAProxy, a replica and PostgreSQL stopped, everything down again.
# About 5 minutes with every image built from nothing; not part of `make test`. Figures: benchmarks/results/deploy.json.
deploy-test: install
	COEXIST_DEPLOY_TEST=1 COEXIST_DEPLOY_FIGURES=benchmarks/results/deploy.json \
		$(BIN)/python -m pytest -p no:cacheprovider tests/deploy/test_compose.py $(PYTEST_ARGS)

# Schemathesis against a running `coexist serve`, every route (tests/deploy/fuzz.py); the default
# size sends well over 2,000 requests, `make test` runs a small one.
FUZZ_EXAMPLES ?= 100
fuzz: install
	$(BIN)/python -m tests.deploy.fuzz --examples $(FUZZ_EXAMPLES)

lint: install
	$(BIN)/ruff check policy_store service trainer tests benchmarks experiments
	$(BIN)/lint-imports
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
