"""Smoke test of `python -m occjax.bench occlusion` on one real frame."""

from __future__ import annotations

import json

from occjax.bench import occlusion as bench


def test_bench_occlusion_smoke(kitti_root, capsys):
    argv = ["--kitti", str(kitti_root), "--frames", "1", "--reference-frames", "1",
            "--repeats", "1", "--json"]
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
