"""Shared base of the experiment configs (configs/kitti{7,5}_<input>.py).

``get_base(num_classes, input_mode, arg)`` builds the whole config; the experiment files only
choose the class count (7 or 5) and ``config.input``, the one field that says what the network
sees (``occjax.input_pipeline.INPUT_MODES``: ``'occ'`` 4D x, y, z, o with the occlusion-modelled
points, the paper; ``'raw'`` 3D x, y, z of the measured points only, plain PointNet; and the
controls ``raw_box``, ``box_fill``, ``occ_self``, ``occ_obstacle``). The sample, the channels and
the model's global features all follow from it. Presets (``arg``):

* ``''`` (default, what ``make exp`` runs): the CPU preset, 160 synthetic frames, PointNet width
  0.25, 128 points, 40 epochs (a few minutes on 2 CPU cores, generation and preprocessing
  included; experiments/README.md has the measured time).
* ``'small'``: a smaller CPU preset for smoke runs: 40 frames, width 0.125, 64 points, 8 epochs.
* ``'paper'``: the paper's setting (full PointNet, PointNet's optimiser schedule, all frames).

Every number the experiment uses lives here: the ground and occlusion sections hold every field
of ``occjax.ground.GroundConfig`` / ``occjax.occlusion.OcclusionConfig`` (their defaults), and
``data.synthetic.scene`` every field of ``occjax.synthetic.SceneConfig``.
"""

from __future__ import annotations

import dataclasses

import ml_collections

PRESETS = ("", "small", "paper")


def _fields(cls) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(dataclasses.asdict(cls()))


def get_base(num_classes: int, input_mode: str, arg: str = "") -> ml_collections.ConfigDict:
    """The config for ``num_classes`` (7 or 5), ``input_mode`` (one of
    ``occjax.input_pipeline.INPUT_MODES``) and preset ``arg``."""
    from occjax.ground import GroundConfig
    from occjax.occlusion import OcclusionConfig
    from occjax.synthetic import SceneConfig

    if arg not in PRESETS:
        raise ValueError(f"unknown preset {arg!r}; presets: {', '.join(repr(p) for p in PRESETS)}")
    from occjax.input_pipeline import input_mode as check_input

    check_input(input_mode)

    c = ml_collections.ConfigDict()
    c.seed = 0
    c.input = input_mode  # what the network sees; occjax.input_pipeline.INPUT_MODES

    # --- data -------------------------------------------------------------------------------
    c.data = ml_collections.ConfigDict()
    c.data.source = "auto"  # 'auto' (KITTI if found, else synthetic) | 'kitti' | 'synthetic'
    c.data.kitti_root = ""  # '' = $KITTI_ROOT or data/kitti (occjax.data.find_kitti_root)
    c.data.cache_dir = "data"  # synthetic scenes and preprocessing caches go below this folder
    # the command line keeps compiled XLA programs in <cache_dir>/jax_cache between runs
    c.data.compile_cache = True
    c.data.num_classes = num_classes
    c.data.person_sitting = "drop"  # 'drop' | 'pedestrian' | 'misc'
    c.data.val_fraction = 0.15  # share of training frames held out for checkpoint selection
    c.data.test_fraction = 0.25  # share of all frames for test when there are no split files
    c.data.split_seed = 0
    c.data.max_train_frames = 0  # 0 = all frames of the split
    c.data.max_val_frames = 0
    c.data.max_test_frames = 0
    c.data.min_points = 1  # objects with fewer measured points are left out (both input modes)
    c.data.frame = "centred"  # 'centred' (box centre subtracted) | 'box' (also rotated by -yaw)
    # Mixed sources: KITTI object roots (comma-separated) whose frames join this run's data,
    # each split by frames on its own (train / val / test as data.source's, tagged
    # "<folder>:<frame id>"); data.mix_share > 0: that share of every training batch comes from
    # them (the rest from data.source's data), 0: all objects pooled as they come.
    c.data.mix_roots = ""
    c.data.mix_share = 0.0
    # Grouped cross-validation (occjax.folds): data.folds K > 0 splits every KITTI root's
    # frames into K folds of whole groups (consecutive scans of one drive stay together; groups
    # from data.group_file, lines '<frame id> <group>', else by scan continuity) and tests on
    # fold data.fold (validation: whole groups of the others).
    c.data.folds = 0
    c.data.fold = 0
    c.data.group_file = ""
    # every box of the run's data perturbed before preprocessing, as a detector's would be
    # (occjax.data.boxes.perturb_frame; standard deviations; all 0 = the labelled boxes)
    c.data.box_noise = ml_collections.ConfigDict(
        {"centre_m": 0.0, "size_frac": 0.0, "yaw_deg": 0.0, "seed": 0})
    c.data.synthetic = ml_collections.ConfigDict()
    c.data.synthetic.num_frames = 160
    c.data.synthetic.seed = 0
    c.data.synthetic.scene = _fields(SceneConfig)

    # --- ground (occjax.ground) ----------------------------------------------------------------
    c.ground_method = "gp"  # 'gp' (polar GP, fit_ground) | 'plane' (RANSAC, fit_ground_plane)
    c.ground = _fields(GroundConfig)

    # --- occlusion (occjax.occlusion) and sampling ---------------------------------------------
    c.occlusion = _fields(OcclusionConfig)
    # The library defaults are sized on real KITTI frames (no overflow on ../shared); the synthetic
    # streets are more crowded, so the experiments bound the capacities higher (fewer dropped
    # occluded points: `python -m occjax.bench quality` counts them). What still overflows is
    # reported by preprocessing and recorded in results.json (data.occlusion_overflow).
    c.occlusion.max_pool_rays = 131072
    c.occlusion.max_rays_per_object = 32768
    c.occlusion.max_occluded_per_object = 262144
    c.sampling = ml_collections.ConfigDict()
    c.sampling.num_points = 128  # points per object fed to the network
    c.sampling.occluded_fraction = 0.5  # target share of o=1 points (occ-type inputs)
    c.sampling.seed = 0  # one fixed sample per object, key fold_in(seed, frame, object)

    # --- model ---------------------------------------------------------------------------------
    c.model = ml_collections.ConfigDict()
    c.model.name = "pointnet"  # 'pointnet' | 'dgcnn' (occjax.models.MODELS)
    c.model.width = 0.25
    c.model.dropout_rate = 0.3
    c.model.regularizer_weight = 0.001  # feature-transform orthogonality loss weight
    c.model.k = 20  # dgcnn only: neighbours of each point
    # pointnet only: shared-MLP matmul operands 'float32' | 'bfloat16' (f32 accumulation; a
    # throughput trial: CPUs without native bf16 may be slower, see occjax.models.pointnet)
    c.model.matmul_dtype = "float32"

    # --- training -----------------------------------------------------------------------------
    c.train = ml_collections.ConfigDict()
    c.train.epochs = 40
    c.train.batch_size = 32
    c.train.lr = 1e-3
    c.train.lr_decay_rate = 0.7
    c.train.lr_decay_every_samples = 20_000  # PointNet: 200k samples; 0 = constant
    c.train.lr_min = 1e-5
    c.train.class_weighting = "none"  # 'none' | 'inverse' | 'sqrt_inverse'
    # Fine-tuning: a training workdir whose best checkpoint gives the initial parameters and
    # batch-norm statistics (same input and model; this run's own data, schedule, epochs and a
    # fresh optimiser); '' = random initialisation. train.freeze: comma-separated parameter
    # name prefixes kept at those values (e.g. 'input_tnet,mlp1'; '' = none). init_from may
    # hold {config}, {seed}, {model}, {input}: this run's (one override for a whole sweep).
    c.train.init_from = ""
    c.train.freeze = ""
    c.train.host_sync_every_steps = 50  # losses reach the host (and are checked) this often
    c.train.augment = ml_collections.ConfigDict()
    c.train.augment.rotate = True
    c.train.augment.scale_min = 0.9
    c.train.augment.scale_max = 1.1
    c.train.augment.jitter_sigma = 0.01
    c.train.augment.jitter_clip = 0.05

    c.eval = ml_collections.ConfigDict()
    c.eval.batch_size = 128

    c.distributed = ml_collections.ConfigDict()
    c.distributed.initialize = False  # jax.distributed.initialize() for multi-host runs
    c.distributed.coordinator_address = ""
    c.distributed.num_processes = 0
    c.distributed.process_id = -1

    if arg == "small":
        c.data.synthetic.num_frames = 40
        c.sampling.num_points = 64
        c.model.width = 0.125
        c.train.epochs = 8
    elif arg == "paper":
        c.data.synthetic.num_frames = 2000
        c.sampling.num_points = 512
        c.model.width = 1.0
        c.train.epochs = 250
        c.train.lr_decay_every_samples = 200_000
        c.train.class_weighting = "none"
        c.train.host_sync_every_steps = 200
    return c
