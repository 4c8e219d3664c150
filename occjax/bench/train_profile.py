"""Where the compiled PointNet train step spends its time: ``python -m occjax.bench train
--profile``.

The step timed by the bench (:class:`occjax.bench.train_steps.JaxRunner`) runs under
``jax.profiler`` for a few steps; every operation of the compiled program that the trace records
(XLA:CPU records one event per top-level operation, a loop as one event) is attributed, by the
``jax.named_scope`` names the model and the train step put in its metadata (``op_name``), to a
part of the step (augmentation, input T-Net, transforms, MLP1, feature T-Net, MLP2, head, loss,
optimiser), within a part to its batch-norm statistics, its pooled layer or the rest, and to the
forward or backward pass (``transpose(...)`` in ``op_name``). The parts' shares are of the
summed operation time (both threads); ``ms_per_step`` is that share of the step's wall time
(median of untraced steps), so the parts add up to the step.
"""

from __future__ import annotations

import collections
import re
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

PARTS = (
    "augment",
    "input_tnet",
    "transforms",
    "mlp1",
    "feature_tnet",
    "mlp2",
    "head",
    "loss",
    "optimizer",
)
SUBPARTS = ("batch_norm", "pooled_layer")

_INSTR_RE = re.compile(r"^\s+(?:ROOT )?%?([\w.\-]+) = .*?op_name=\"([^\"]*)\"", re.M)


def classify(op_name: str) -> tuple[str, str, str]:
    """(part, subpart, pass) of an operation from its ``op_name`` metadata: part one of
    :data:`PARTS` or ``'other'``; subpart ``'batch_norm'``, ``'pooled_layer'`` or ``'layers'``
    (inside a part with shared-MLP layers) or ``''``; pass ``'backward'`` (a transpose of the
    forward), ``'forward'`` (inside the differentiated loss) or ``''`` (outside it)."""
    tokens = [t for t in re.split(r"[/()]", op_name) if t]
    part = next((t for t in tokens if t in PARTS), "other")
    sub = next((t for t in tokens if t in SUBPARTS), "")
    if not sub and part in ("input_tnet", "mlp1", "feature_tnet", "mlp2"):
        sub = "layers"
    if "transpose" in tokens:
        direction = "backward"
    elif "jvp" in tokens:
        direction = "forward"
    else:
        direction = ""
    return part, sub, direction


def entry_ops(hlo_text: str) -> dict[str, str]:
    """{instruction name: op_name} of the entry computation of a compiled module's text."""
    start = hlo_text.find("\nENTRY")
    if start < 0:
        raise ValueError("no ENTRY computation in the compiled module's text")
    return {m.group(1): m.group(2) for m in _INSTR_RE.finditer(hlo_text[start:])}


def op_times(trace_dir: str | Path, module: str, names: set[str]) -> dict[str, float]:
    """Summed duration (ns) per top-level operation ``names`` of ``module`` in the trace."""
    import jax

    files = sorted(Path(trace_dir).rglob("*.xplane.pb"))
    if not files:
        raise FileNotFoundError(f"no *.xplane.pb under {trace_dir}")
    data = jax.profiler.ProfileData.from_file(str(files[-1]))
    out: dict[str, float] = collections.defaultdict(float)
    for plane in data.planes:
        for line in plane.lines:
            for ev in line.events:
                stats = dict(ev.stats)
                if stats.get("hlo_module") == module and stats.get("hlo_op") in names:
                    out[stats["hlo_op"]] += ev.duration_ns
    return dict(out)


def profile_step(runner, steps: int = 3, untraced: int = 5, top: int = 15) -> dict[str, Any]:
    """The breakdown of ``runner``'s compiled train step (a warmed-up
    :class:`~occjax.bench.train_steps.JaxRunner`): ``step_ms`` (median untraced step),
    ``parts`` [{part, subpart, pass, ms_per_step, share}] (largest first), ``by_part``
    {part: share}, ``top_ops`` (the ``top`` largest operations)."""
    import jax

    text = runner.train_fn.as_text()
    module = re.search(r"HloModule (\S+?)[,\s]", text)
    if module is None:
        raise ValueError("no HloModule name in the compiled step's text")
    ops = entry_ops(text)
    walls = []
    for _ in range(untraced):
        t0 = time.perf_counter()
        runner.train(1)
        walls.append(time.perf_counter() - t0)
    step_ms = 1e3 * statistics.median(walls)
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp)
        try:
            runner.train(steps)
        finally:
            jax.profiler.stop_trace()
        times = op_times(tmp, module.group(1), set(ops))
    total = sum(times.values())
    if total <= 0:
        raise RuntimeError("the trace recorded no operation of the train step")
    groups: dict[tuple[str, str, str], float] = collections.defaultdict(float)
    by_part: dict[str, float] = collections.defaultdict(float)
    for name, ns in times.items():
        key = classify(ops[name])
        groups[key] += ns
        by_part[key[0]] += ns
    parts = [
        {
            "part": p,
            "subpart": s,
            "pass": d,
            "share": ns / total,
            "ms_per_step": step_ms * ns / total,
        }
        for (p, s, d), ns in sorted(groups.items(), key=lambda kv: -kv[1])
    ]
    top_ops = [
        {"op": n, "op_name": ops[n], "share": ns / total, "ms_per_step": step_ms * ns / total}
        for n, ns in sorted(times.items(), key=lambda kv: -kv[1])[:top]
    ]
    return {
        "step_ms": step_ms,
        "traced_steps": steps,
        "op_ms_per_step_summed": total / 1e6 / steps,
        "parts": parts,
        "by_part": {p: v / total for p, v in sorted(by_part.items(), key=lambda kv: -kv[1])},
        "top_ops": top_ops,
    }


def print_profile(prof: dict[str, Any]) -> None:
    print(
        f"train step {prof['step_ms']:.0f} ms (median untraced); operations "
        f"{prof['op_ms_per_step_summed']:.0f} ms per step summed over threads"
    )
    print(f"{'part':14s} {'subpart':13s} {'pass':9s} {'ms/step':>8s} {'share':>6s}")
    for r in prof["parts"]:
        print(
            f"{r['part']:14s} {r['subpart']:13s} {r['pass']:9s} {r['ms_per_step']:8.1f} "
            f"{100 * r['share']:5.1f}%"
        )
    print("by part: " + ", ".join(f"{p} {100 * v:.1f}%" for p, v in prof["by_part"].items()))
