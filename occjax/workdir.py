"""A run's folder: one run at a time (:class:`WorkdirLock`), the config a rerun must match
(:func:`check_workdir_config`) and the data it must find (:func:`check_data_pin`), written once
every check has passed (:func:`write_run_config`), the metrics lines of the epochs kept
(:func:`read_metrics`)."""

from __future__ import annotations

import fcntl
import json
import os
from pathlib import Path
from typing import Any

from occjax import config as config_lib
from occjax.files import atomic_write_json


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


def read_json(path: Path) -> Any:
    """The JSON of ``path``; ValueError naming the file and the line where it is broken."""
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON (line {err.lineno} column {err.colno}: "
                         f"{err.msg}); delete it or restore it from a copy") from None
    except UnicodeDecodeError as err:
        raise ValueError(f"{path} is not a JSON text file ({err.reason})") from None


def read_metrics(path: Path, up_to_epoch: int) -> list[dict]:
    """Lines of metrics.jsonl with epoch <= up_to_epoch (later ones are from a lost epoch; the
    last line cut short by a kill is dropped). A line that is not a metrics object (no integer
    ``epoch``) raises ValueError naming the file and line."""
    if not path.is_file():
        return []
    lines = []
    texts = path.read_text().splitlines()
    for number, text in enumerate(texts, start=1):
        try:
            line = json.loads(text)
        except json.JSONDecodeError:
            if number == len(texts):  # a kill during the append
                continue
            raise ValueError(f"{path} line {number} is not valid JSON; delete that line") from None
        epoch = line.get("epoch") if isinstance(line, dict) else None
        if isinstance(epoch, bool) or not isinstance(epoch, int):
            raise ValueError(f"{path} line {number}: not a metrics line with an integer epoch "
                             f"(epoch={epoch!r}); delete that line")
        lines.append(line)
    return [x for x in lines if x["epoch"] <= up_to_epoch]


# Config fields added after runs were made, with the value that reproduces those runs: a
# config.json without one resumes as if it held that value.
ADDED_FIELDS = {"model.matmul_dtype": "float32",
                "data.box_noise": {"centre_m": 0.0, "size_frac": 0.0, "yaw_deg": 0.0, "seed": 0}}
# Fields that differ between the processes of one run (or between a run and its resume on
# another cluster allocation): never compared.
PER_PROCESS_FIELDS = ("distributed.process_id", "distributed.coordinator_address")
# The key of config.json that pins the data a run trains on (data_pin: source, root, frame_list)
DATA_PIN = "data_pin"


def read_run_config(workdir: Path) -> dict | None:
    """``workdir/config.json`` (legacy configs upgraded), or None when there is none;
    ValueError naming the file when it is broken."""
    path = workdir / "config.json"
    if not path.is_file():
        return None
    data = read_json(path)
    if not isinstance(data, dict):
        raise ValueError(f"{path} does not hold a config (a JSON object); delete it")
    return config_lib.upgrade_legacy(data)


def comparable(config_json: dict) -> dict:
    """What must match for a rerun to continue a run: the config less ``train.epochs`` (which
    may grow, to extend a run), the per-process fields and the data pin; fields added later
    take their neutral default."""
    config = json.loads(json.dumps(config_json))  # a deep copy
    config.pop(DATA_PIN, None)
    config.get("train", {}).pop("epochs", None)
    for dotted in PER_PROCESS_FIELDS:
        *parents, name = dotted.split(".")
        node = config
        for parent in parents:
            node = node.get(parent, {}) if isinstance(node, dict) else {}
        if isinstance(node, dict):
            node.pop(name, None)
    for dotted, value in ADDED_FIELDS.items():
        *parents, name = dotted.split(".")
        node = config
        for parent in parents:
            node = node.setdefault(parent, {})
        node.setdefault(name, value)
    return config


def check_workdir_config(workdir: Path, config_json: dict) -> None:
    """Raises ValueError when ``workdir/config.json`` holds another config (see
    :func:`comparable` for what may differ). Process 0 alone calls it (the others' per-process
    fields differ, and the file may or may not be there yet when they would look)."""
    old = read_run_config(workdir)
    if old is None:
        return
    a, b = comparable(old), comparable(config_json)
    if a != b:
        diff = sorted(_diff_keys(a, b))
        raise ValueError(
            f"{workdir / 'config.json'} holds a run with a different config (differs at "
            f"{', '.join(diff[:8])}); use another --workdir or delete that one"
        )


def data_pin(record: dict) -> dict:
    """What identifies the data of a run: its source, resolved root and a fingerprint of its
    frame list (every split's frame ids), and the resolved ``data.mix_roots`` where it mixes
    some in."""
    pin = {k: record.get(k) for k in ("source", "root", "frame_list")}
    if record.get("mix_roots"):
        pin["mix_roots"] = list(record["mix_roots"])
    return pin


def check_data_pin(workdir: Path, pin: dict) -> None:
    """Raises ValueError when ``workdir/config.json`` pins other data than ``pin`` (a rerun
    whose data resolves elsewhere, e.g. without the ``$KITTI_ROOT`` of the first run). A run
    without a pin (made before runs pinned their data) takes this one. Only the keys of ``pin``
    are compared (the root alone can be checked before the data is generated or listed)."""
    old = read_run_config(workdir)
    if old is None or not isinstance(old.get(DATA_PIN), dict):
        return
    was, now = old[DATA_PIN], pin
    if {k: was.get(k) for k in now} == now:
        return
    if (was.get("source"), was.get("root")) != (now.get("source"), now.get("root")):
        what = f"it resolves to {now.get('source')} data at {now.get('root')}"
    elif "mix_roots" in now and was.get("mix_roots") != now["mix_roots"]:
        what = (f"its data.mix_roots resolve to {now['mix_roots']}, the run's to "
                f"{was.get('mix_roots')}")
    else:
        what = "its frames differ"
    raise ValueError(
        f"{workdir / 'config.json'} pins the run's data to {was.get('source')} data at "
        f"{was.get('root')} (frame list {was.get('frame_list')}), but this command's data "
        f"differs: {what}. Point data.kitti_root (or $KITTI_ROOT) at the run's data, or use "
        "another --workdir"
    )


def write_run_config(workdir: Path, config_json: dict, pin: dict) -> None:
    """Writes ``workdir/config.json``: the config and its data pin (atomically)."""
    atomic_write_json(workdir / "config.json", {**config_json, DATA_PIN: pin})


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in set(a) | set(b):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]
