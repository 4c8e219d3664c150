"""What the network sees: input modes, batches, and on-device augmentation with explicit keys.

``config.input`` names one of :data:`INPUT_MODES`; it alone decides which cached sample the
network reads (``occjax.frame.SAMPLE_MODES``), its channels and whether the box size is given
(``input_mode``; no other config field encodes it). The preprocessed objects (see
:mod:`occjax.preprocess`) hold a fixed sample of ``P`` points per object and mode in the velodyne
frame, channels (x, y, z, o) with o = 1 for occlusion-modelled points. Here they are

* normalised per object (:func:`normalise`): x, y, z relative to the box's geometric centre
  (``frame='centred'``, velodyne axes kept) or in the box frame (``frame='box'``: rotated by
  -yaw as well); o is never touched;
* cut to the model's input channels (``input_dim`` 4: x, y, z, o; 3: x, y, z);
* batched: :func:`train_batches` shuffles per epoch from ``(seed, epoch)`` and drops the
  remainder (fixed shapes); :func:`eval_batches` keeps every object and pads the last batch,
  returning a ``valid`` flag per row;
* augmented inside the jit-compiled train step (:func:`augment`): rotation about the vertical
  axis, per-object scaling and per-point jitter of x, y, z of valid points only.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class InputMode:
    """What one value of ``config.input`` feeds the network.

    sample: the cached sample (``occjax.frame.SAMPLE_MODES``). channels: 4 (x, y, z, o) or 3
    (x, y, z). box_size: the box's (l, w, h) in m go to the classifier head as a global feature.
    """

    sample: str
    channels: int
    box_size: bool = False

    @property
    def global_dim(self) -> int:
        return 3 if self.box_size else 0


INPUT_MODES = {
    "occ": InputMode("occ", 4),  # the paper: measured + occluded points, o channel
    "raw": InputMode("raw", 3),  # plain PointNet: measured points only
    "raw_box": InputMode("raw", 3, box_size=True),  # measured points + the box's l, w, h
    "box_fill": InputMode("box_fill", 4),  # o = 1 points uniform in the box, no ray casting
    "occ_self": InputMode("occ_self", 4),  # only the self-occluded points
    "occ_obstacle": InputMode("occ_obstacle", 4),  # only the obstacle-occluded points
}


def input_mode(name: str) -> InputMode:
    """The InputMode of ``config.input``; ValueError naming the valid ones."""
    if name not in INPUT_MODES:
        raise ValueError(f"config.input must be one of {', '.join(INPUT_MODES)}, got {name!r}")
    return INPUT_MODES[name]


@dataclasses.dataclass(frozen=True)
class Objects:
    """N objects ready for the model.

    Attributes:
      points: (N, P, D) float32 normalised points (D = input_dim), m (o channel 0/1).
      mask: (N, P) bool valid points.
      labels: (N,) int32 class ids.
      occluded: (N,) int8 KITTI occlusion level (0..3).
      frame_ids: (N,) str frame of each object.
      index: (N,) int32 object's index in its frame.
      globals: (N, G) float32 per-object global features (G = 3: box l, w, h in m, for
        ``raw_box``; G = 0 otherwise).
    """

    points: np.ndarray
    mask: np.ndarray
    labels: np.ndarray
    occluded: np.ndarray
    frame_ids: np.ndarray
    index: np.ndarray
    globals: np.ndarray | None = None

    def __post_init__(self):
        if self.globals is None:
            object.__setattr__(self, "globals", np.zeros((len(self.labels), 0), np.float32))

    def __len__(self) -> int:
        return int(self.labels.shape[0])


def normalise(points: np.ndarray, boxes: np.ndarray, frame: str = "centred") -> np.ndarray:
    """Object points relative to their box.

    Args:
      points: (N, P, C>=3) float32 velodyne-frame points, m; channels beyond 3 pass through.
      boxes: (N, 7) (x, y, z, l, w, h, yaw) geometric centre and heading.
      frame: 'centred' (subtract the centre) or 'box' (also rotate by -yaw into the box frame).
    Returns:
      (N, P, C) float32.
    """
    if frame not in ("centred", "box"):
        raise ValueError(f"data.frame must be 'centred' or 'box', got {frame!r}")
    out = np.array(points, np.float32, copy=True)
    xyz = out[..., :3] - boxes[:, None, :3].astype(np.float32)
    if frame == "box":
        c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
        x, y = xyz[..., 0].copy(), xyz[..., 1].copy()
        xyz[..., 0] = c[:, None] * x + s[:, None] * y
        xyz[..., 1] = -s[:, None] * x + c[:, None] * y
    out[..., :3] = xyz
    return out


def network_inputs(arrays: dict[str, Any], mode: InputMode, frame: str = "centred"
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the network reads of preprocessed per-object arrays (``occjax.preprocess`` /
    ``occjax.frame.process_frame``), every object kept: training, ``predict`` and
    ``evaluate`` all build their inputs here.

    Returns (points (N, P, D) float32: the mode's sample normalised (``frame``) and cut to its
    channels, mask (N, P) bool, globals (N, G) float32: the box's l, w, h in m for a mode with
    ``box_size``, else G = 0).
    """
    boxes = arrays["box"]
    points = normalise(arrays[f"points_{mode.sample}"], boxes, frame)[..., : mode.channels]
    glob = (np.asarray(boxes)[:, 3:6].astype(np.float32) if mode.box_size
            else np.zeros((len(boxes), 0), np.float32))
    return points, np.asarray(arrays[f"mask_{mode.sample}"]), glob


def model_inputs(arrays: dict[str, Any], mode: InputMode, *, frame: str = "centred",
                 min_points: int = 1) -> Objects:
    """Preprocessed per-object arrays (``occjax.preprocess``) -> the network's Objects.

    Keeps the objects with at least ``min_points`` measured points (the same objects for every
    input mode) and takes their :func:`network_inputs`.
    """
    keep = arrays["n_points"] >= int(min_points)
    kept = {k: arrays[k][keep] for k in ("box", f"points_{mode.sample}", f"mask_{mode.sample}")}
    points, mask, glob = network_inputs(kept, mode, frame)
    return Objects(
        points=points,
        mask=mask,
        labels=arrays["class_id"][keep].astype(np.int32),
        occluded=arrays["occluded"][keep].astype(np.int8),
        frame_ids=arrays["frame_id"][keep],
        index=arrays["index"][keep].astype(np.int32),
        globals=glob,
    )


def concat_objects(parts: Sequence[Objects]) -> Objects:
    """One Objects of several (same P, D and G), in order."""
    if len(parts) == 1:
        return parts[0]
    return Objects(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                      for f in dataclasses.fields(Objects)})


@dataclasses.dataclass(frozen=True)
class MixedObjects:
    """A training set of several sources drawn in fixed shares per batch.

    parts: the sources' Objects (the first is the primary one: an epoch is one pass over it);
    shares: (len(parts),) share of every batch from each part, summing to 1
    (:func:`mixed_batch_counts` rounds them to objects).
    """

    parts: tuple[Objects, ...]
    shares: tuple[float, ...]

    def __post_init__(self):
        if len(self.parts) != len(self.shares) or len(self.parts) < 2:
            raise ValueError("MixedObjects needs two or more parts with one share each")
        if min(self.shares) <= 0 or abs(sum(self.shares) - 1.0) > 1e-6:
            raise ValueError(f"the shares of a mixed training set must be > 0 and sum to 1, "
                             f"got {self.shares}")

    @property
    def labels(self) -> np.ndarray:
        return np.concatenate([p.labels for p in self.parts])

    def __len__(self) -> int:
        return sum(len(p) for p in self.parts)


def mixed_batch_counts(shares: Sequence[float], batch_size: int) -> list[int]:
    """Objects of each part in a batch of ``batch_size``: the parts after the first get
    ``round(share * batch_size)`` each, the first the rest; ValueError when a part gets none."""
    rest = [int(round(s * batch_size)) for s in shares[1:]]
    counts = [batch_size - sum(rest), *rest]
    if min(counts) < 1:
        raise ValueError(f"train.batch_size={batch_size} is too small for the shares "
                         f"{tuple(shares)} (a part would get {min(counts)} objects per batch)")
    return counts


def mixed_train_batches(mixed: MixedObjects, batch_size: int, seed: int, epoch: int
                        ) -> Iterator[dict]:
    """One epoch of batches that each hold exactly :func:`mixed_batch_counts` objects of every
    part (the first part's objects first). An epoch is one pass over the first part in an
    order of ``(seed, epoch, 0)``; the other parts are drawn in orders of ``(seed, epoch, part,
    pass)``, passing over them as often as needed. Keys as :func:`train_batches`."""
    counts = mixed_batch_counts(mixed.shares, batch_size)
    steps = len(mixed.parts[0]) // counts[0]
    if steps < 1:
        raise ValueError(f"the primary training set has {len(mixed.parts[0])} objects, fewer "
                         f"than its {counts[0]} per batch")
    orders = []
    for j, (part, k) in enumerate(zip(mixed.parts, counts, strict=True)):
        if len(part) == 0:
            raise ValueError(f"part {j} of the mixed training set has no objects")
        need, passes, order = steps * k, 0, []
        while sum(map(len, order)) < need:
            key = [seed, epoch, j] if j == 0 else [seed, epoch, j, passes]
            order.append(np.random.default_rng(key).permutation(len(part)))
            passes += 1
        orders.append(np.concatenate(order)[:need])
    for i in range(steps):
        rows = [take(part, orders[j][i * k:(i + 1) * k])
                for j, (part, k) in enumerate(zip(mixed.parts, counts, strict=True))]
        yield {key: np.concatenate([r[key] for r in rows])
               for key in ("points", "mask", "globals", "labels")}


def take(objects: Objects, idx: np.ndarray) -> dict[str, np.ndarray]:
    """The batch arrays (points, mask, globals, labels) of ``objects[idx]``."""
    return {"points": objects.points[idx], "mask": objects.mask[idx],
            "globals": objects.globals[idx], "labels": objects.labels[idx]}


def num_train_steps(n: int, batch_size: int) -> int:
    """Steps per epoch of :func:`train_batches` (remainder dropped)."""
    return n // batch_size


def train_batches(objects: Objects, batch_size: int, seed: int, epoch: int) -> Iterator[dict]:
    """Shuffled full batches for one epoch; the order depends only on (seed, epoch).

    Yields dicts with points (B, P, D) f32, mask (B, P) bool, globals (B, G) f32, labels (B,)
    int32.
    """
    n = len(objects)
    if n < batch_size:
        raise ValueError(
            f"train set has {n} objects, fewer than train.batch_size={batch_size}; "
            "lower the batch size or use more frames"
        )
    order = np.random.default_rng([seed, epoch]).permutation(n)
    for i in range(num_train_steps(n, batch_size)):
        idx = order[i * batch_size : (i + 1) * batch_size]
        yield {
            "points": objects.points[idx],
            "mask": objects.mask[idx],
            "globals": objects.globals[idx],
            "labels": objects.labels[idx],
        }


def eval_batches(objects: Objects, batch_size: int) -> Iterator[dict]:
    """Every object once, in order; the last batch padded with rows whose ``valid`` is False."""
    n = len(objects)
    for start in range(0, n, batch_size):
        idx = np.arange(start, min(start + batch_size, n))
        pad = batch_size - idx.size
        valid = np.concatenate([np.ones(idx.size, bool), np.zeros(pad, bool)])
        idx = np.concatenate([idx, np.full(pad, idx[0], idx.dtype)])
        yield {
            "points": objects.points[idx],
            "mask": objects.mask[idx],
            "globals": objects.globals[idx],
            "labels": objects.labels[idx],
            "valid": valid,
        }


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Augmentation of x, y, z (never o) in the train step.

    Attributes:
      rotate: rotate each object by a uniform angle in [0, 2 pi) about the vertical (z) axis.
      scale_min, scale_max: per-object isotropic scale factor, uniform; (1, 1) = off.
      jitter_sigma, jitter_clip: per-point Gaussian jitter (m), clipped to +-clip; sigma 0 = off.
    """

    rotate: bool = True
    scale_min: float = 1.0
    scale_max: float = 1.0
    jitter_sigma: float = 0.0
    jitter_clip: float = 0.05


def augment(key: jax.Array, points: jax.Array, mask: jax.Array, config: AugmentConfig,
            box_size: jax.Array | None = None):
    """Augmented copy of a batch (pure, jit-able).

    Args:
      key: PRNG key.
      points: (B, P, D) f32, D >= 3; channels 0..2 are x, y, z, the rest pass through unchanged.
      mask: (B, P) bool; invalid points are returned unchanged.
      config: which augmentations.
      box_size: optional (B, G) f32 box sizes (m), scaled with their object.
    Returns:
      (B, P, D) f32; with ``box_size``, (points, (B, G) scaled box sizes).
    """
    b = points.shape[0]
    k_rot, k_scale, k_jit = jax.random.split(key, 3)
    xyz = points[..., :3]
    scale = jnp.ones((b, 1, 1), points.dtype)
    if config.rotate:
        theta = jax.random.uniform(k_rot, (b,), minval=0.0, maxval=2.0 * jnp.pi)
        c, s = jnp.cos(theta)[:, None], jnp.sin(theta)[:, None]
        x, y = xyz[..., 0], xyz[..., 1]
        xyz = jnp.stack([c * x - s * y, s * x + c * y, xyz[..., 2]], axis=-1)
    if config.scale_max != 1.0 or config.scale_min != 1.0:
        scale = jax.random.uniform(
            k_scale, (b, 1, 1), minval=config.scale_min, maxval=config.scale_max
        )
        xyz = xyz * scale
    if config.jitter_sigma > 0:
        noise = config.jitter_sigma * jax.random.normal(k_jit, xyz.shape)
        xyz = xyz + jnp.clip(noise, -config.jitter_clip, config.jitter_clip)
    xyz = jnp.where(mask[..., None], xyz, points[..., :3])
    out = jnp.concatenate([xyz, points[..., 3:]], axis=-1)
    if box_size is None:
        return out
    return out, box_size * scale[:, 0]
