"""Shared fixtures. Tests on real KITTI frames use ``kitti_root`` and skip where it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import jax
import pytest
from xla_options import xla_flags

# Every program of the suite (and of its subprocesses) compiled with occjax's CPU compiler
# options, as training compiles its programs (tests/xla_options.py). XLA reads XLA_FLAGS when
# the backend starts, which no import above does.
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {xla_flags()}".strip()

# ../shared/kitti beside the checkout (present for developers and CI, absent in a user's clone);
# OCCJAX_TEST_KITTI points elsewhere.
SHARED_KITTI = Path(
    os.environ.get(
        "OCCJAX_TEST_KITTI", Path(__file__).resolve().parents[1].parent / "shared" / "kitti"
    )
)


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    """The real KITTI sample frames (20 training, 5 testing, 1 SemanticKITTI scan)."""
    if not (SHARED_KITTI / "training" / "velodyne").is_dir():
        pytest.skip(f"real KITTI sample frames not found at {SHARED_KITTI} (set OCCJAX_TEST_KITTI)")
    return SHARED_KITTI


@pytest.fixture(scope="session")
def semantic_kitti_scan(kitti_root: Path) -> tuple[Path, Path]:
    """(velodyne .bin, .label) of the SemanticKITTI scan in the sample."""
    seq = kitti_root / "semantickitti" / "sequences" / "00"
    scan, labels = seq / "velodyne" / "000000.bin", seq / "labels" / "000000.label"
    if not (scan.is_file() and labels.is_file()):
        pytest.skip(f"SemanticKITTI scan not found under {seq}")
    return scan, labels


@pytest.fixture(scope="session", autouse=True)
def compilation_cache(tmp_path_factory):
    """Programs of one shape compile once per session: the training tests build fresh jitted
    steps for every run, and a persistent XLA cache (in a fresh folder) serves the repeats."""
    old = (jax.config.jax_compilation_cache_dir,
           jax.config.jax_persistent_cache_min_compile_time_secs,
           jax.config.jax_persistent_cache_min_entry_size_bytes)
    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("xla")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    yield
    jax.config.update("jax_compilation_cache_dir", old[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old[1])
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", old[2])
