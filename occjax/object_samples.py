"""The network's samples of an object: one fixed sample of ``num_points`` points per input mode.

Sample modes (the network's input is chosen later by ``config.input``, see
``occjax.input_pipeline.INPUT_MODES``; all modes of an object share its measured points):

* ``raw``: measured points only (o = 0), the 3D baseline;
* ``occ``: measured and occluded points, ``round(P * occluded_fraction)`` occluded (the paper);
* ``occ_self`` / ``occ_obstacle``: as ``occ`` with only the self- / obstacle-occluded points;
* ``box_fill``: the ``occ`` sample with each occluded point replaced by a point drawn uniformly
  inside the box (same count): the box extent without any visibility reasoning.

PRNG: the frame key is ``fold_in(key(seed), frame number)``, split into (ground key, objects
key); object i samples with ``fold_in(objects key, i)`` (``box_fill`` draws its in-box points
with ``fold_in(that, 1)``), so an object's sample does not depend on the other boxes.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from occjax.occlusion import SOURCE_OBSTACLE, SOURCE_SELF, OccludedObject
from occjax.sampling import sample_modes

SAMPLE_MODES = ("raw", "occ", "occ_self", "occ_obstacle", "box_fill")


def _uniform_in_boxes(key, boxes, shape):
    """(M, P, 3) points drawn uniformly inside each (M, 7) box."""
    u = jax.random.uniform(key, (*shape, 3), minval=-0.5, maxval=0.5)
    local = u * boxes[:, None, 3:6]
    c, s = jnp.cos(boxes[:, 6])[:, None], jnp.sin(boxes[:, 6])[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return jnp.stack([x, y, local[..., 2]], axis=-1) + boxes[:, None, :3]


@functools.partial(jax.jit, static_argnames=("num_points", "occluded_fraction", "ray_slots"))
def sample_objects(
    objects: OccludedObject,
    boxes,
    box_mask,
    key,
    *,
    num_points: int,
    occluded_fraction: float,
    index=None,
    ray_slots: int | None = None,
) -> dict[str, jax.Array]:
    """One sample of ``num_points`` points per object and mode (see the module docstring).

    Args:
      objects: OccludedObject with leading axis M; boxes (M, 7) f32, box_mask (M,) bool.
      key: the frame key; object i uses ``fold_in(split(key)[1], index[i])``.
      index: (M,) int32 each row's box number in its frame (default ``arange(M)``; a chunk of
        the object stage passes its rows).
      ray_slots: static, optional: the objects' ray slots R (``max_rays_per_object`` of the
        program that packed them; its measured points lie in slots ``[0, R)``, its occluded
        ones after). The same samples; the measured side is drawn over those slots only
        (``occjax.sampling.sample_modes``).
    Returns:
      ``points_<mode>`` (M, P, 4) f32 (x, y, z velodyne frame m, o) and ``mask_<mode>`` (M, P)
      bool for every mode of SAMPLE_MODES.
    """
    _, k_objects = jax.random.split(key)
    if index is None:
        index = jnp.arange(box_mask.shape[0])
    keys = jax.vmap(lambda i: jax.random.fold_in(k_objects, i))(jnp.asarray(index, jnp.int32))
    measured = objects.mask & (objects.source == 0)
    masks = {
        "raw": measured,
        "occ": objects.mask,
        "occ_self": measured | (objects.mask & (objects.source == SOURCE_SELF)),
        "occ_obstacle": measured | (objects.mask & (objects.source == SOURCE_OBSTACLE)),
    }
    # the modes of an object share its key: one sampler over the stacked masks draws its random
    # scores once for all modes (sample_modes: the same numbers as a sampler per mode)
    names = tuple(masks)
    fractions = jnp.array(
        [0.0 if mode == "raw" else occluded_fraction for mode in names], jnp.float32
    )
    per_object = jax.vmap(
        lambda k, p, m: sample_modes(k, p, m, num_points, fractions, measured_rows=ray_slots),
        in_axes=(0, 0, 1),
    )
    pts, ok = per_object(keys, objects.points, jnp.stack([masks[mode] for mode in names]))
    pts, ok = jnp.moveaxis(pts, 1, 0), jnp.moveaxis(ok, 1, 0)  # (modes, M, P, ...)
    out = {}
    for i, mode in enumerate(names):
        out[f"points_{mode}"] = pts[i].astype(jnp.float32)
        out[f"mask_{mode}"] = ok[i] & box_mask[:, None]
    occ, occ_mask = out["points_occ"], out["mask_occ"]
    fill_keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
    fill = jax.vmap(lambda k, b: _uniform_in_boxes(k, b[None], (1, num_points))[0])(
        fill_keys, boxes
    )
    is_occ = (occ[..., 3:] > 0.5) & occ_mask[..., None]
    out["points_box_fill"] = jnp.concatenate(
        [jnp.where(is_occ, fill, occ[..., :3]), occ[..., 3:]], axis=-1
    )
    out["mask_box_fill"] = occ_mask
    return out


def empty_samples(num_points: int) -> dict[str, np.ndarray]:
    """The per-mode sample arrays of a frame without objects."""
    out = {}
    for mode in SAMPLE_MODES:
        out[f"points_{mode}"] = np.zeros((0, num_points, 4), np.float32)
        out[f"mask_{mode}"] = np.zeros((0, num_points), bool)
    return out
