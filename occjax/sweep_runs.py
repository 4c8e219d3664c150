"""A sweep's runs and their cached evaluations: what ``occjax.sweep`` (which runs them) and
``occjax.sweep_summary`` (which reads them) both need.

A run is one ``python -m occjax.train`` of a config and seed in its workdir; it is finished once
its ``results.json`` holds its test results. Its evaluation on a real KITTI folder is cached as
``<workdir>/eval_<folder name>-<8 hex digits of its path>.json``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path


@dataclasses.dataclass(frozen=True)
class Run:
    config: str  # e.g. "kitti7_occ"
    seed: int
    workdir: Path
    model: str | None = None  # --set model.name=<model>; None: the config's own (PointNet)

    @property
    def finished(self) -> bool:
        """The run has a complete results.json (a damaged one, e.g. cut short or ``{}``, does
        not count: the run is trained again, which resumes from its checkpoints and rewrites
        it)."""
        return results_problem(self.workdir / "results.json") is None

    @property
    def label(self) -> str:
        """The run's group (seeds apart): ``<config>`` or ``<model>/<config>``."""
        return self.config if self.model is None else f"{self.model}/{self.config}"


def results_problem(path: Path) -> str | None:
    """Why ``path`` is not a finished run's results.json (None when it is one)."""
    if not path.is_file():
        return "missing"
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        return f"unreadable ({err})"
    if not isinstance(data, dict) or not isinstance(data.get("test"), dict):
        return "no test results in it"
    return None


def eval_name(root) -> str:
    """``<folder name>-<8 hex digits of its resolved path>``: names a run's evaluation file."""
    path = Path(root).resolve()
    slug = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in path.name) or "root"
    return f"{slug}-{hashlib.sha256(str(path).encode()).hexdigest()[:8]}"


def eval_path(run: Run, root) -> Path:
    """``<run workdir>/eval_<name>.json``: the cached evaluation of a run on ``root``."""
    return run.workdir / f"eval_{eval_name(root)}.json"


def run_fingerprint(run: Run) -> str:
    """16 hex digits of the run's results.json (a run trained again gets another)."""
    return hashlib.sha256((run.workdir / "results.json").read_bytes()).hexdigest()[:16]


def load_eval(run: Run, root, data_fingerprint: str | None = None) -> dict | None:
    """The cached evaluation summary of a finished run on ``root``; None when there is none or
    it is stale: another evaluation version, a run trained again (its results.json changed) or,
    given ``data_fingerprint``, a folder that changed."""
    from occjax.evaluate import EVAL_VERSION

    path = eval_path(run, root)
    if not (run.finished and path.is_file()):
        return None
    try:
        record = json.loads(path.read_text())
        fresh = (record["version"] == EVAL_VERSION
                 and record["run_fingerprint"] == run_fingerprint(run)
                 and data_fingerprint in (None, record["data_fingerprint"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return record["summary"] if fresh else None
