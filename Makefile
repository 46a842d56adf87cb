# grainforge: two commands do all the set-up on a fresh Debian 12 machine (as root):
#   make demo   the whole pipeline on the bundled snow scan, into out/snow
#   make test   the lint and the test suite (runs YADE, LIGGGHTS and LAMMPS under MPI for real)
# Both install what is missing: Debian's yade, liggghts, lammps and openmpi-bin (and python3-venv), then a virtual
# environment in .venv with grainforge installed editable with all its extras.

SHELL  := /bin/bash
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.grainforge-installed
DEBIAN_PACKAGES := yade liggghts lammps openmpi-bin

.PHONY: demo test lint test-all bench setup system clean

demo: setup
	$(BIN)/grainforge run examples/snow.toml

test: setup lint
	$(BIN)/python -m pytest

# ruff: the lint rules and the formatting of pyproject.toml's [tool.ruff]
lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test-all: setup
	$(BIN)/python -m pytest -m ""

bench: setup
	$(BIN)/python benchmarks/run.py

setup: system $(STAMP)

# Debian packages, installed only when missing; a clear message when that needs root.
system:
	@missing=""; \
	command -v yade >/dev/null 2>&1 || missing="$$missing yade"; \
	command -v liggghts >/dev/null 2>&1 || missing="$$missing liggghts"; \
	command -v lmp >/dev/null 2>&1 || missing="$$missing lammps"; \
	command -v mpirun >/dev/null 2>&1 || missing="$$missing openmpi-bin"; \
	$(PYTHON) -c 'import venv, ensurepip' >/dev/null 2>&1 || missing="$$missing python3-venv"; \
	/usr/bin/python3 -c 'import numpy, scipy.optimize' >/dev/null 2>&1 || missing="$$missing python3-numpy python3-scipy"; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" != 0 ]; then \
	    echo "grainforge needs the Debian packages:$$missing. Run make as root, or first: sudo apt-get install$$missing" >&2; \
	    exit 1; \
	  fi; \
	  echo "installing Debian packages:$$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	else \
	  echo "Debian packages present: $(DEBIAN_PACKAGES) (and YADE's python3 has numpy and scipy)"; \
	fi

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[all,test]'
	touch $(STAMP)

clean:
	rm -rf out .pytest_cache
