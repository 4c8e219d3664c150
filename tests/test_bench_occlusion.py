"""Smoke test of `python -m occjax.bench occlusion` on one real frame."""

from __future__ import annotations

import json

import pytest

from occjax.bench import occlusion as bench


def test_bench_occlusion_smoke(kitti_root, capsys):
    # the frozen f3bb188 baseline compiles ~1 min: left to the benchmark itself
    argv = ["--kitti", str(kitti_root), "--frames", "1", "--reference-frames", "1",
            "--repeats", "1", "--json", "--no-baseline"]
    assert bench.main(argv) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("ms_per_frame", "reference_ms_per_frame", "speedup", "frames", "objects",
                "points_per_frame", "n_overflow"):
        assert key in out
    assert out["frames"] == 1 and out["objects"] == 1 and out["n_overflow"] == 0
    assert out["points_per_frame"] > 100_000
    assert out["reference_abs_count_diff"] == {"measured": 0, "obstacle": 0, "self": 0}
    assert out["speedup"] > 1
    # what is timed is what preprocessing runs
    assert out["timed_function"] == "occjax.frame.occlude_frame"
    # the split of a frame's time: every stage measured, and together about the whole frame
    stages = out["stage_ms_per_frame"]
    for name in ("pad_and_h2d", "ground_first_pass", "ground_second_pass", "candidates", "pool",
                 "slice", "pack", "sample"):
        assert name in stages
    assert stages["ground_first_pass"] > 0 and stages["pool"] > 0 and stages["pack"] > 0
    moved = out["transfers_per_frame"]
    assert moved["h2d"] >= 3 and moved["d2h"] >= 2  # scan + boxes in; the needs and rays out
    assert moved["h2d_bytes"] > 100_000 * 16  # the padded scan (N' x 4 f32) at least
    assert out["speedup_vs_baseline"] != out["speedup_vs_baseline"]  # NaN without the baseline
    # the ground and the rest of the frame, comparable with the baseline's own split
    grouped = out["stage_ms_grouped"]
    assert set(grouped) == {"ground", "rest"} and grouped["ground"] > 0
    assert grouped["ground"] + grouped["rest"] == pytest.approx(out["ms_per_frame"])
    assert out["baseline_stage_ms_per_frame"] == {} and out["stage_ratio_vs_baseline"] == {}
    assert out["ground_variants_ms_per_frame"] == {}  # only with --ground-variants


def test_ground_variants_turn_off_one_rule_each():
    """``--ground-variants``: each variant differs from the default in the fields of its rule
    only, and the last turns all three off (the rules the f3bb188 ground did not have)."""
    import dataclasses

    from occjax.ground import GroundConfig

    default = GroundConfig()
    variants = bench.ground_variants(default)
    assert list(variants) == ["default", "no_second_pass", "no_lateral_rule",
                              "no_robust_fusion", "all_three_off"]
    base = dataclasses.asdict(default)

    def changed(config):
        return {k: v for k, v in dataclasses.asdict(config).items() if base[k] != v}

    assert changed(variants["default"]) == {}
    assert changed(variants["no_second_pass"]) == {"second_pass": False}
    assert changed(variants["no_lateral_rule"]) == {"lateral_sectors": 0}
    assert changed(variants["no_robust_fusion"]) == {"fuse_above_scale": 0.0}
    assert changed(variants["all_three_off"]) == {
        "second_pass": False, "lateral_sectors": 0, "fuse_above_scale": 0.0}
