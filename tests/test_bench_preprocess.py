"""Smoke test of ``python -m occjax.bench preprocess``: two real frames, measured cold in a
fresh process (every program compiled there)."""

from __future__ import annotations

import json

from occjax.bench import preprocess as bench


def test_bench_preprocess_smoke(kitti_root, capsys):
    assert bench.main(["--kitti", str(kitti_root), "--frames", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("frames", "objects", "total_s", "compile_s", "programs", "ms_per_frame_steady",
                "frames_per_s"):
        assert key in out, key
    assert out["frames"] == 2 and out["objects"] >= 2 and out["source"] == "kitti"
    # a fresh process: the per-frame programs were compiled there (ground, candidates, pool,
    # object stage, samples, PRNG), by the frame that needed them first
    assert out["programs"] >= 5
    assert out["programs_by_function"]["jit(_ground)"] == 1
    assert 0 < out["compile_s"] < out["total_s"]
    assert out["frames_compiling"] >= 1
    assert out["frames_per_s"] > 0 and out["n_overflow"] == 0
    if out["steady_frames"]:
        assert 0 < out["ms_per_frame_steady"] < 1000 * out["total_s"]


def test_fresh_env_has_no_persistent_cache(monkeypatch):
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "/somewhere")
    env = bench.fresh_env()
    assert "JAX_COMPILATION_CACHE_DIR" not in env
    assert env["JAX_ENABLE_COMPILATION_CACHE"] == "false"
