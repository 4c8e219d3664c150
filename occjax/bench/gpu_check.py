"""GPU check: on a machine with an NVIDIA GPU, JAX for CUDA and the benchmarks on it (one JSON).

``make gpu-check`` = ``python -m occjax.bench gpu_check [--budget-s 290] [--no-install]
[--install-torch]``

Where ``nvidia-smi`` lists a GPU: installs ``jax[cuda12]`` at the installed jax version into
this environment (unless JAX already sees a GPU, or ``--no-install``), checks that JAX now runs
on it, then runs in fresh processes

* the train benchmark, PointNet at full width, batch 32, 512 points, 4D
  (``python -m occjax.bench train --json --preset full``; it compares with PyTorch, which is
  optional: without torch the benchmark's ``--model dgcnn`` mode is run instead, which times
  the same JAX PointNet as its reference -- ``--install-torch`` installs torch from PyPI first);
* the occlusion benchmark (``python -m occjax.bench occlusion --json``, NumPy reference on the
  first 4 frames),

and prints one JSON object: the GPU, the JAX backend and devices, each step's seconds and
result (or error), and ``ok``. Exit status 0 when every step ran, 1 otherwise. The steps share
a wall-clock budget (default 290 s, within ``make gpu-check``'s 5 minutes).

Where no NVIDIA GPU is present it prints a JSON object with ``skipped: true`` and the reason
and exits 0 (so it passes on the CPU-only CI).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from typing import Any

OCCLUSION_ARGS = ("--json", "--reference-frames", "4")
TRAIN_ARGS = ("--json", "--preset", "full")


def find_gpus() -> tuple[list[str], str | None]:
    """(GPU lines of ``nvidia-smi -L``, None) or ([], why there is none)."""
    exe = shutil.which("nvidia-smi")
    if exe is None:
        return [], "no NVIDIA GPU: nvidia-smi not found"
    try:
        proc = subprocess.run([exe, "-L"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as err:
        return [], f"no NVIDIA GPU: nvidia-smi -L failed ({err})"
    gpus = [line.strip() for line in proc.stdout.splitlines() if line.strip().startswith("GPU")]
    if proc.returncode != 0 or not gpus:
        why = (proc.stderr or proc.stdout).strip().splitlines()
        return [], "no NVIDIA GPU: nvidia-smi -L lists none" + (f" ({why[-1]})" if why else "")
    return gpus, None


class Budget:
    def __init__(self, seconds: float):
        self.end = time.monotonic() + seconds

    def left(self) -> float:
        return self.end - time.monotonic()


def run_step(cmd: list[str], budget: Budget, *, json_out: bool = True) -> dict[str, Any]:
    """Runs ``cmd`` within what is left of the budget; {ok, seconds, result | error}."""
    left = budget.left()
    if left < 5:
        return {"ok": False, "seconds": 0.0, "error": "no time left in the budget"}
    t0 = time.monotonic()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=left)
    except subprocess.TimeoutExpired:
        return {"ok": False, "seconds": time.monotonic() - t0,
                "error": f"timed out after {left:.0f} s: {' '.join(cmd)}"}
    out: dict[str, Any] = {"ok": proc.returncode == 0, "seconds": time.monotonic() - t0,
                           "returncode": proc.returncode}
    if proc.returncode != 0:
        out["error"] = (proc.stderr or proc.stdout)[-2000:]
        return out
    if json_out:
        lines = [x for x in proc.stdout.strip().splitlines() if x.startswith("{")]
        try:
            out["result"] = json.loads(lines[-1])
        except (IndexError, json.JSONDecodeError):
            out.update(ok=False, error="no JSON object in the output: " + proc.stdout[-1000:])
    else:
        out["output"] = proc.stdout.strip()[-2000:]
    return out


JAX_PROBE = (
    "import json, jax; d = jax.devices(); "
    "print(json.dumps({'jax': jax.__version__, 'backend': jax.default_backend(), "
    "'devices': [str(x) for x in d]}))"
)


def jax_probe(budget: Budget) -> dict[str, Any]:
    return run_step([sys.executable, "-c", JAX_PROBE], budget)


def torch_available() -> bool:
    proc = subprocess.run([sys.executable, "-c", "import torch"], capture_output=True)
    return proc.returncode == 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m occjax.bench gpu_check")
    parser.add_argument("--budget-s", type=float, default=290.0,
                        help="wall-clock seconds for all steps together")
    parser.add_argument("--no-install", action="store_true",
                        help="do not install jax[cuda12] (use the JAX that is installed)")
    parser.add_argument("--install-torch", action="store_true",
                        help="install torch from PyPI for the PyTorch comparison")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    gpus, why = find_gpus()
    if not gpus:
        print(json.dumps({"skipped": True, "reason": why, "ok": True}))
        return 0
    budget = Budget(args.budget_s)
    report: dict[str, Any] = {"skipped": False, "gpus": gpus, "steps": {}}
    steps = report["steps"]
    probe = jax_probe(budget)
    on_gpu = probe.get("ok") and probe["result"]["backend"] == "gpu"
    if not on_gpu and not args.no_install:
        import jax  # the installed version, which the CUDA build must match

        spec = f"jax[cuda12]=={jax.__version__}"
        steps["install"] = run_step(
            [sys.executable, "-m", "pip", "install", "--quiet", spec], budget, json_out=False
        )
        steps["install"]["package"] = spec
        probe = jax_probe(budget)
    steps["jax"] = probe
    on_gpu = bool(probe.get("ok")) and probe["result"]["backend"] == "gpu"
    report["backend"] = probe.get("result", {}).get("backend")
    if not on_gpu:
        report["ok"] = False
        report["error"] = "JAX does not run on the GPU (see steps.jax / steps.install)"
        print(json.dumps(report))
        return 1
    if args.install_torch and not torch_available():
        steps["install_torch"] = run_step(
            [sys.executable, "-m", "pip", "install", "--quiet", "torch"], budget, json_out=False
        )
    bench = [sys.executable, "-m", "occjax.bench"]
    env_note = None
    if torch_available():
        steps["train"] = run_step([*bench, "train", *TRAIN_ARGS], budget)
    else:
        env_note = ("torch is not installed: the train benchmark ran in its --model dgcnn mode, "
                    "whose reference is the same JAX PointNet (full width, batch 32, 512 "
                    "points, 4D); install torch (--install-torch) for the PyTorch comparison")
        steps["train"] = run_step([*bench, "train", *TRAIN_ARGS, "--model", "dgcnn"], budget)
    steps["occlusion"] = run_step([*bench, "occlusion", *OCCLUSION_ARGS], budget)
    if env_note:
        report["note"] = env_note
    report["ok"] = all(step.get("ok") for step in steps.values())
    report["seconds_left"] = round(budget.left(), 1)
    print(json.dumps(report))
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
