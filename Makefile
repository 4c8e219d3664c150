# occjax: the two commands a user types are `make test` and `make exp CONFIG=kitti7_occ`.
SHELL := /bin/bash
PYTHON_BOOT ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
PY := $(VENV)/bin/python
CONFIG ?= kitti7_occ
WORKDIR ?= experiments/$(CONFIG)
ARGS ?=
STAMP := $(VENV)/.installed-dev
# XLA on CPU frees and re-faults its large temporaries every step; keeping freed memory in the
# process saves ~20% of a training step (measured by `python -m occjax.bench train`).
MALLOC_TUNABLES := glibc.malloc.arena_max=1:glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=17179869184
RUN_ENV := GLIBC_TUNABLES=$(MALLOC_TUNABLES)

.PHONY: install install-bench test lint exp sweep bench clean

# Create the virtual environment and install occjax with its dev extra; redone when
# pyproject.toml changes.
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON_BOOT) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

install: $(STAMP)

# The PyTorch reference of `python -m occjax.bench train`: the CPU build where a local wheel
# provides it; otherwise PyPI's torch (which on x86-64 Linux brings CUDA libraries).
install-bench: $(STAMP)
	$(PY) -m pip install --quiet "torch==2.13.0+cpu" 2>/dev/null || { \
	  echo "torch CPU build not available here; installing torch from PyPI"; \
	  $(PY) -m pip install --quiet "torch>=2.4"; }

# Two pytest workers (pytest-xdist), a test file per worker at a time: most of the suite's time
# is XLA compilation, which runs on one core per process. TEST_WORKERS=0 runs in this process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests

lint: $(STAMP)
	$(PY) -m ruff check occjax configs tests

exp: $(STAMP)
	$(RUN_ENV) $(PY) -m occjax.train --config "$(CONFIG)" --workdir "$(WORKDIR)" $(ARGS)

sweep: $(STAMP)
	$(RUN_ENV) $(PY) -m occjax.sweep $(ARGS)

# The ablation in one command: every input mode x PointNet, DGCNN x 7, 5 classes x 3 seeds
# (experiments/ablation/<model>/kitti<n>_<input>/seed<k>), then every run tested on the real
# KITTI frames of KITTI_EVAL (left out where that folder has no training/label_2).
KITTI_EVAL ?= ../shared/kitti
ABLATION_INPUTS ?= occ,raw,raw_box,box_fill,occ_self,occ_obstacle
ABLATION_MODELS ?= pointnet,dgcnn
.PHONY: sweep-ablation
sweep-ablation: $(STAMP)
	$(RUN_ENV) $(PY) -m occjax.sweep --name ablation --inputs $(ABLATION_INPUTS) \
	  --models $(ABLATION_MODELS) \
	  $(if $(wildcard $(KITTI_EVAL)/training/label_2),--eval-kitti $(KITTI_EVAL)) $(ARGS)

# The part of the ablation measured on the 2-core CPU (experiments/README.md, about 75 min):
# 7 classes, PointNet x every input mode x 3 seeds, DGCNN x raw, occ x seeds 0 1.
ABLATION_EVAL = $(if $(wildcard $(KITTI_EVAL)/training/label_2),--eval-kitti $(KITTI_EVAL))
.PHONY: sweep-ablation-cpu
sweep-ablation-cpu: $(STAMP)
	$(RUN_ENV) $(PY) -m occjax.sweep --name ablation --classes 7 --inputs $(ABLATION_INPUTS) \
	  --models pointnet $(ABLATION_EVAL) $(ARGS)
	$(RUN_ENV) $(PY) -m occjax.sweep --name ablation --classes 7 --inputs raw,occ \
	  --models dgcnn --seeds 0 1 $(ABLATION_EVAL) $(ARGS)
	$(RUN_ENV) $(PY) -m occjax.sweep --name ablation --classes 7 --inputs $(ABLATION_INPUTS) \
	  --models pointnet,dgcnn --summary-only $(ABLATION_EVAL)

bench: $(STAMP)
	$(PY) -m occjax.bench occlusion $(ARGS)

# On an NVIDIA GPU: jax[cuda12] into the venv, then the train and occlusion benchmarks on it, one
# JSON object (about 5 minutes); without a GPU it prints the reason and exits 0.
.PHONY: gpu-check
gpu-check: $(STAMP)
	timeout 330 $(PY) -m occjax.bench gpu_check

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info
