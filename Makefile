# Two commands: `make run` (serve the shipped model on the demo objects) and `make test`.
# Both create .venv on first use; nothing else needs installing by hand (see .ci/run for the
# Debian GL libraries the renderer needs on a bare machine).

PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip --disable-pip-version-check -q

.PHONY: run test test-fast lint venv venv-dev proto clean-venv image image-test reliability

# Runtime only (what the Docker image carries): no torch.
$(VENV)/.runtime: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -e .
	touch $@

# Runtime + training/export (torch CPU wheel) + test tools.
$(VENV)/.dev: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -e '.[train,dev]'
	touch $(VENV)/.runtime $@

venv: $(VENV)/.runtime
venv-dev: $(VENV)/.dev

run: $(VENV)/.runtime
	$(VENV)/bin/gmflow serve $(ARGS)

# ruff, configured in pyproject.toml; CI (.ci/run) runs it through `make test`.
lint: $(VENV)/.dev
	$(VENV)/bin/ruff check .

test: lint
	$(PY) -m pytest -q $(ARGS)

test-fast: $(VENV)/.dev
	$(PY) -m pytest -q -m "not slow" $(ARGS)

# The container image built from the Dockerfile with buildah, and run and checked for real
# (root, buildah and debootstrap; docs/deployment.md). Not part of `make test`.
image:
	scripts/image.sh build

image-test: $(VENV)/.dev
	PYTHON=$(PY) scripts/image.sh build test

# The reliability suite at production scale, about an hour of both cores (docs/reliability.md);
# ARGS="--scale 0.02" for a few minutes' check. Not part of `make test`.
reliability: $(VENV)/.dev
	$(PY) -m tests.reliability.run $(ARGS)

proto: $(VENV)/.dev
	PYTHON=$(PY) scripts/gen_proto.sh

clean-venv:
	rm -rf $(VENV)
