"""A run's folder: one run at a time (:class:`WorkdirLock`), the config a rerun must match
(:func:`check_workdir_config`), the metrics lines of the epochs kept (:func:`read_metrics`)."""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path
from typing import Any

from occjax import config as config_lib


class WorkdirLock:
    """An exclusive lock on ``<workdir>/.lock`` (flock): one run per workdir at a time."""

    def __init__(self, workdir: Path):
        self.path = workdir / ".lock"
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self.fd)
            raise RuntimeError(
                f"{workdir} is in use by another run (lock {self.path}); wait "
                "for it to finish or use another --workdir"
            ) from None

    def release(self) -> None:
        if self.fd is not None:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None


def read_metrics(path: Path, up_to_epoch: int) -> list[dict]:
    """Lines of metrics.jsonl with epoch <= up_to_epoch (later ones are from a lost epoch; a
    line cut short by a kill is dropped)."""
    if not path.is_file():
        return []
    lines = []
    for text in path.read_text().splitlines():
        try:
            lines.append(json.loads(text))
        except json.JSONDecodeError:
            continue
    return [x for x in lines if isinstance(x, dict) and x.get("epoch", 1 << 30) <= up_to_epoch]


# Config fields added after runs were made, with the value that reproduces those runs: a
# config.json without one resumes as if it held that value.
ADDED_FIELDS = {"model.matmul_dtype": "float32",
                "data.box_noise": {"centre_m": 0.0, "size_frac": 0.0, "yaw_deg": 0.0, "seed": 0}}


def check_workdir_config(workdir: Path, config_json: dict) -> None:
    """Raises ValueError when ``workdir/config.json`` holds another config (except
    ``train.epochs``, which may change to extend a run)."""
    path = workdir / "config.json"
    if not path.is_file():
        return
    old = config_lib.upgrade_legacy(json.loads(path.read_text()))
    a, b = json.loads(json.dumps(old)), json.loads(json.dumps(config_json))  # deep copies
    for config in (a, b):
        config.get("train", {}).pop("epochs", None)
        for dotted, value in ADDED_FIELDS.items():  # a field added later: its neutral default
            *parents, name = dotted.split(".")
            node = config
            for parent in parents:
                node = node.setdefault(parent, {})
            node.setdefault(name, value)
    if a != b:
        diff = sorted(_diff_keys(a, b))
        raise ValueError(
            f"{path} holds a run with a different config (differs at "
            f"{', '.join(diff[:8])}); use another --workdir or delete that one"
        )


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in set(a) | set(b):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]
