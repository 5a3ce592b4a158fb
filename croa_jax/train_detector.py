"""Training of the SECOND-style detector on simulated scans (SPEC §8).

Notation: ``A`` anchors per scan (``nx · ny · 2``), ``G = NUM_CARS`` ground-
truth slots, boxes ``(x, y, z, l, w, h, θ)`` in the ego frame
(:mod:`croa_jax.detector_data`).

Target assignment (OpenPCDet ``AxisAlignedTargetAssigner`` for SECOND's car
class): the IoU between anchors and ground truth is the axis-aligned BEV IoU
of the boxes rotated to their nearest axis (|θ| closer to π/2 swaps l and
w); an anchor is positive if its best IoU with a labelled car is ≥ 0.6,
negative if < 0.45, ignored in between, and for every labelled car the
anchor(s) of highest IoU are positive too. Anchors overlapping an *ignored*
car (too few points, outside the range) with IoU ≥ 0.45 are ignored.

Loss (SECOND; OpenPCDet weights): sigmoid focal loss (α = 0.25, γ = 2) over
positive and negative anchors, smooth-L1 (β = 1/9) on the 7 residuals of the
positives with the sine-error heading term ``sin(θ_p − θ_t)`` (written as
``sin θ_p cos θ_t`` vs ``cos θ_p sin θ_t``), and cross-entropy on the 2-bin
direction of the positives; ``L = L_cls + 2 L_loc + 0.2 L_dir``, each summed
over the batch and divided by the number of positives. Adam-W with a
one-cycle cosine schedule (OpenPCDet's ``adam_onecycle``), gradient clipping
at norm 10.

Data are generated on the fly from keys (``detector_data``): sample i of
the training split uses ``fold_in(key_train, i)``, the validation split uses
another key, so the two never share a layout. A checkpoint
(``checkpoint.msgpack``: parameters, optimiser state, step, loss history;
flax serialization) is written every epoch and a run resumes from it.
:func:`evaluate` scores a parameter set with :func:`croa_jax.metrics.ap_r40`
on held-out scans; :func:`main` is the CLI ``croa-jax train-detector``.

Budgeted training: ``--time-budget S`` anneals the one-cycle learning rate by
elapsed time (``progress = max(step / total, time / S)``), so a run of a
fixed wall time ends annealed; ``--crop CX CY`` trains on random BEV windows
(a 64 × 64-cell window makes a CPU step ~6× cheaper than the full
160 × 80 grid; the network is fully convolutional). The shipped weights'
JSON (``croa_jax/weights/second_small.json``) records the command, data
size, steps, wall time, machine and the held-out AP.

Cached training (the CPU recipe). On the 2-core CPU (quiet, load 1.5) an
uncached step spends ~10.5 ms a scan on data (lidar scan 4.4, voxelisation
4.0, target assignment 2.0 ms) against ~20 ms for forward + backward at a
64 × 64 window (batch 8; full 160 × 80 grid: 86–113 ms); at load 3–4 every
figure roughly doubles. ``--cache`` therefore generates the training set once
(:func:`build_cache`: a SMALL scan has ~60 k points but only ~3 k occupied
voxels of 89,600, stored as flat indices and float16 features, ~47 kB a
scan; ``OUT/dataset.npz`` is reused on resume) and every step densifies its
batch (~2.3 ms a scan) and assigns targets on the fly. ``--flip`` mirrors
samples left-right; on the cached path every sample gets its own crop
window, and ``--crop-focus P`` centres it (± a quarter window) on a labelled
car with probability P. A cached step costs 5.9 ms a scan at 32 × 32 and
21.6 ms at 64 × 64 (batch 8, quiet machine). The backbone's receptive field
is only ~10 cells (4 m), so small windows lose little context: in 8-minute
runs on the loaded CPU, 32 × 32 windows with P = 0.7 (2,030 steps of 8)
reached 56.6 % held-out AP_R40 BEV moderate against 52.3 % for 48 × 48 /
P = 0.5 (1,017 steps), 55.3 % for 24 × 24 / P = 0.8 and 42.8 % for uniform
64 × 64 windows (607 steps, 7 min); the uncached 64 × 64 run of 40 min got
44.8 %. Multi-threaded Eigen (``XLA_FLAGS=--xla_cpu_multi_thread_eigen=true``;
the ``croa-jax`` console script selects single-threaded Eigen unless
XLA_FLAGS is set) makes a step only ~5 % faster on the quiet machine
(cached 32 × 32: 5.9 vs 6.2 ms a scan; uncached 64 × 64: 31 vs 33 ms); the
CPU recipe ran with it, and no training run hung. The recipe's one-hour
run (8,000 cached scans, 32 × 32 windows, P = 0.7, batch 8, lr 3e-3, flip,
``--time-budget 3400``: 39,213 steps, 314 k windows, 39 epochs, 57 min of
training at load ~4 plus 8.5 min of cache generation) reached 86.1 % held-out
AP_R40 BEV moderate (3D 77.2 %) with the SMALL configuration.

Catalogue cars and fine-tuning. With every car's l, w and h drawn
independently, nothing in a scan links a car's visible face to its length,
and the network predicts about the mean length (≈ 4.4 m) for every car: in
the evaluation's loop 4.47 m for the 3.8 m target and 4.30 m for the 5.1 m
obstacles, which costs many IoU-0.7 matches. ``catalogue_fraction`` makes a
share of the cars the scenarios' own vehicle models
(:data:`croa_jax.detector_data.VEHICLE_CATALOGUE`), ``lidar_points_per_ring``
matches the scans to the evaluation's lidar (1,024), and ``init_weights``
starts from trained weights. The shipped ``second_small`` weights are the
H100 weights (``second_small_h100``) fine-tuned this way for 35 min on the
2-core CPU (``catalogue_fraction=0.5``, 1,024 points per ring): held-out AP_R40
BEV moderate 86.1 % on catalogue cars (72.9 % before) and 80.6 % on uniform
sizes (81.8 % before), and in the loop CROA's AP 40.8 → 72.9 % (README, "The
shipped detector"). The catalogue is what matters: scanning the loop at the
H100 weights' own 2,048 points per ring moved their AP only to 42.9 %.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

from croa_jax import detector_data as data
from croa_jax import lidar_mjx, metrics, second
from croa_jax.types import Box

POS_IOU = 0.6
NEG_IOU = 0.45


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training settings.

    Attributes:
        model: "small" or "large" (:data:`second.SMALL` / :data:`second.LARGE`).
        num_train: training scans (layouts); num_val: validation scans.
        epochs: passes over the training split.
        batch_size: scans per step.
        lr: peak learning rate of the one-cycle schedule.
        weight_decay: Adam-W decay.
        seed: PRNG seed of the data and the initialisation.
        lidar_channels / lidar_points_per_ring: lidar pattern (defaults:
            the evaluation's ``LidarConfig()``).
        model_override: a custom :class:`second.SecondConfig` instead of ``model``.
        crop: optional (cx, cy) BEV training window in cells (see ``_batch``).
        cache: generate the training scans once and reuse them every epoch
            (stored sparsely, see :func:`build_cache`); otherwise every step
            scans its layouts again.
        flip: with ``cache``, mirror each training sample left-right
            (y → −y, θ → −θ) with probability 1/2 (exact for the symmetric
            lidar pattern).
        crop_focus: with ``cache`` and ``crop``, the probability that a
            sample's window is centred (± a quarter window) on one of its
            labelled cars instead of placed uniformly: more positive anchors,
            hence more box-regression signal, per step.
        catalogue_fraction: share of training cars that are the built-in
            scenarios' vehicle models instead of uniform sizes
            (:func:`croa_jax.detector_data.random_layout`).
        init_weights: optional weights prefix (``<prefix>.msgpack/.json`` as
            written by :func:`croa_jax.second.save_weights`) to start from
            instead of a random initialisation (fine-tuning); its model
            configuration must equal :attr:`model_config`. A checkpoint in the
            output folder still takes precedence (resume).
    """

    model: str = "small"
    num_train: int = 2000
    num_val: int = 200
    epochs: int = 20
    batch_size: int = 8
    lr: float = 1.5e-3
    weight_decay: float = 0.01
    seed: int = 0
    lidar_channels: int = 64
    lidar_points_per_ring: int = 2048
    model_override: second.SecondConfig | None = None
    crop: tuple | None = None
    cache: bool = False
    flip: bool = False
    crop_focus: float = 0.0
    catalogue_fraction: float = 0.0
    init_weights: str | None = None

    def __post_init__(self):
        if not 0.0 <= self.catalogue_fraction <= 1.0:
            raise ValueError(f"catalogue_fraction must lie in [0, 1], got {self.catalogue_fraction}")
        if self.init_weights is not None and not os.path.exists(self.init_weights + ".msgpack"):
            raise ValueError(f"init_weights: no {self.init_weights}.msgpack")
        if self.flip and not self.cache:
            raise ValueError("flip augmentation needs cache=True (--cache)")
        if not 0.0 <= self.crop_focus <= 1.0 or (self.crop_focus > 0 and (self.crop is None or not self.cache)):
            raise ValueError(f"crop_focus must be in [0, 1] and needs crop and cache, got {self.crop_focus}")
        if self.crop is not None:
            nx, ny, _ = self.model_config.grid_shape
            cx, cy = self.crop
            if cx % 2 or cy % 2 or not (0 < cx <= nx and 0 < cy <= ny):
                raise ValueError(f"crop must be even cell counts within the grid {nx} × {ny}, got {self.crop}")
        if self.model not in ("small", "large"):
            raise ValueError(f"model must be 'small' or 'large', got {self.model!r}")
        for name in ("num_train", "epochs", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TrainConfig.{name} must be ≥ 1")
        if self.num_val < 0 or self.lr <= 0:
            raise ValueError("num_val must be ≥ 0 and lr > 0")

    @property
    def model_config(self) -> second.SecondConfig:
        if self.model_override is not None:
            return self.model_override
        return second.SMALL if self.model == "small" else second.LARGE

    @property
    def lidar(self) -> lidar_mjx.LidarConfig:
        return lidar_mjx.LidarConfig(channels=self.lidar_channels, points_per_ring=self.lidar_points_per_ring)

    @property
    def steps_per_epoch(self) -> int:
        return max(self.num_train // self.batch_size, 1)


# ----------------------------------------------------------------- targets


def _nearest_bev(b: jax.Array) -> jax.Array:
    """(..., 4) axis-aligned x1, y1, x2, y2 of boxes rotated to the nearest axis."""
    rot = jnp.abs(second.limit_period(b[..., 6], 0.5, math.pi))
    swap = rot > math.pi / 4
    l = jnp.where(swap, b[..., 4], b[..., 3])
    w = jnp.where(swap, b[..., 3], b[..., 4])
    return jnp.stack([b[..., 0] - l / 2, b[..., 1] - w / 2, b[..., 0] + l / 2, b[..., 1] + w / 2], axis=-1)


def _aa_iou(a: jax.Array, b: jax.Array) -> jax.Array:
    """(N, M) IoU of axis-aligned boxes a (N, 4) and b (M, 4)."""
    lt = jnp.maximum(a[:, None, :2], b[None, :, :2])
    rb = jnp.minimum(a[:, None, 2:], b[None, :, 2:])
    wh = jnp.maximum(rb - lt, 0.0)
    inter = wh[..., 0] * wh[..., 1]
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / jnp.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-6)


def assign_targets(gt: jax.Array, labelled: jax.Array, ignored: jax.Array, config: second.SecondConfig):
    """Anchor targets of one scan (module docstring).

    Args:
        gt: (G, 7) boxes; labelled: (G,) bool; ignored: (G,) bool.
        config: detector configuration (static).

    Returns:
        labels: (A,) int32, 1 positive, 0 negative, −1 ignored;
        reg: (A, 7) residual targets (meaningful for positives);
        dir: (A,) int32 direction bin.
    """
    anc = second.anchors(config).reshape(-1, 7)
    iou = _aa_iou(_nearest_bev(anc), _nearest_bev(gt))  # (A, G)
    iou_lab = jnp.where(labelled[None, :], iou, -1.0)
    best_gt = jnp.argmax(iou_lab, axis=1)
    best = jnp.max(iou_lab, axis=1)
    gt_best = jnp.max(iou_lab, axis=0)  # (G,)
    forced = jnp.any((iou_lab == gt_best[None, :]) & labelled[None, :] & (gt_best[None, :] > 0), axis=1)
    forced_gt = jnp.argmax(jnp.where((iou_lab == gt_best[None, :]) & labelled[None, :], 1.0, 0.0), axis=1)
    pos = (best >= POS_IOU) | forced
    match = jnp.where(best >= POS_IOU, best_gt, forced_gt)
    near_ignored = jnp.any(jnp.where(ignored[None, :], iou, 0.0) >= NEG_IOU, axis=1)
    neg = (best < NEG_IOU) & ~pos & ~near_ignored
    labels = jnp.where(pos, 1, jnp.where(neg, 0, -1)).astype(jnp.int32)
    g = gt[match]
    reg = second.encode_boxes(g, anc)
    off = second.limit_period(g[:, 6] - config.dir_offset, 0.0, 2 * math.pi)
    dir_t = jnp.clip(jnp.floor(off / math.pi), 0, 1).astype(jnp.int32)
    return labels, reg, dir_t


# ------------------------------------------------------------------- losses


def _smooth_l1(x: jax.Array, beta: float = 1.0 / 9.0) -> jax.Array:
    ax = jnp.abs(x)
    return jnp.where(ax < beta, 0.5 * ax * ax / beta, ax - 0.5 * beta)


def detection_loss(outputs, targets):
    """SECOND loss of a batch (module docstring).

    Args:
        outputs: (cls (B, nx, ny, A), box (B, nx, ny, A, 7), dir (B, nx, ny, A, 2)).
        targets: (labels (B, N), reg (B, N, 7), dir (B, N)), N = nx · ny · A.

    Returns:
        (total, dict of the three terms) scalars.
    """
    cls, box, dirs = outputs
    labels, reg_t, dir_t = targets
    b = cls.shape[0]
    logit = cls.reshape(b, -1)
    box = box.reshape(b, -1, 7)
    dirs = dirs.reshape(b, -1, 2)
    pos = (labels == 1).astype(logit.dtype)
    care = (labels >= 0).astype(logit.dtype)
    num_pos = jnp.maximum(jnp.sum(pos), float(b))  # ≥ 1 per scan: few-positive batches cannot blow up
    p = jax.nn.sigmoid(logit)
    alpha, gamma = 0.25, 2.0
    ce = optax.sigmoid_binary_cross_entropy(logit, pos)
    p_t = pos * p + (1 - pos) * (1 - p)
    a_t = pos * alpha + (1 - pos) * (1 - alpha)
    focal = a_t * (1 - p_t) ** gamma * ce
    l_cls = jnp.sum(focal * care) / num_pos
    # sine-error heading
    s_p = jnp.sin(box[..., 6]) * jnp.cos(reg_t[..., 6])
    s_t = jnp.cos(box[..., 6]) * jnp.sin(reg_t[..., 6])
    pred = jnp.concatenate([box[..., :6], s_p[..., None]], axis=-1)
    tgt = jnp.concatenate([reg_t[..., :6], s_t[..., None]], axis=-1)
    l_loc = jnp.sum(_smooth_l1(pred - tgt) * pos[..., None]) / num_pos
    dir_ce = optax.softmax_cross_entropy_with_integer_labels(dirs, dir_t)
    l_dir = jnp.sum(dir_ce * pos) / num_pos
    total = l_cls + 2.0 * l_loc + 0.2 * l_dir
    return total, {"cls": l_cls, "loc": l_loc, "dir": l_dir}


# --------------------------------------------------------------- train step


def _batch(keys, lidar, model_config, crop=None, catalogue_fraction=0.0):
    """Generate scans + targets of a batch of keys (inside jit).

    With ``crop = (cx, cy)`` (even cell counts) the BEV input and the anchor
    targets are cut to a random cx × cy window (one per batch, at even
    offsets so block 2's stride stays aligned): the network is fully
    convolutional, and a smaller window makes a CPU step cheaper.
    """
    pts, valid, gt, lab, ign, _ = jax.vmap(
        lambda k: data.make_sample(k, lidar, model_config, catalogue_fraction=catalogue_fraction))(keys)
    bev = jax.vmap(lambda p, v: second.voxelize(p, v, model_config))(pts, valid)
    targets = jax.vmap(lambda g, l, i: assign_targets(g, l, i, model_config))(gt, lab, ign)
    if crop is not None:
        nx, ny, _ = model_config.grid_shape
        a = model_config.num_anchors_per_cell
        cx, cy = crop
        k = jax.random.fold_in(keys[0], 99)
        ox = 2 * jax.random.randint(k, (), 0, (nx - cx) // 2 + 1)
        oy = 2 * jax.random.randint(jax.random.fold_in(k, 1), (), 0, (ny - cy) // 2 + 1)
        b = bev.shape[0]
        bev = jax.lax.dynamic_slice(bev, (0, ox, oy, 0), (b, cx, cy, bev.shape[-1]))

        def cut(t):
            t = t.reshape(b, nx, ny, a, *t.shape[2:])
            t = jax.lax.dynamic_slice(t, (0, ox, oy) + (0,) * (t.ndim - 3), (b, cx, cy) + t.shape[3:])
            return t.reshape(b, cx * cy * a, *t.shape[4:])

        targets = tuple(cut(t) for t in targets)
    return bev, targets


def onecycle_lr(progress: float, peak: float) -> float:
    """One-cycle learning rate at training progress ∈ [0, 1] (OpenPCDet's adam_onecycle shape).

    Cosine warm-up from peak / 10 to peak over the first 30 %, then cosine
    annealing to peak / 1000.
    """
    p = min(max(float(progress), 0.0), 1.0)
    if p < 0.3:
        lo, hi, t = peak / 10.0, peak, p / 0.3
        return lo + (hi - lo) * 0.5 * (1 - math.cos(math.pi * t))
    lo, hi, t = peak / 1000.0, peak, (p - 0.3) / 0.7
    return lo + (hi - lo) * 0.5 * (1 + math.cos(math.pi * t))


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """Adam-W with gradient clipping; the learning rate is an injected
    hyper-parameter set before every step from :func:`onecycle_lr` (so a
    time-budgeted run can anneal by elapsed time)."""

    def chain(learning_rate):
        return optax.chain(optax.clip_by_global_norm(10.0),
                           optax.adamw(learning_rate, b1=0.95, b2=0.99, weight_decay=cfg.weight_decay))

    return optax.inject_hyperparams(chain)(learning_rate=cfg.lr / 10.0)


def _set_lr(opt_state, lr: float):
    hp = dict(opt_state.hyperparams)
    hp["learning_rate"] = jnp.asarray(lr, jnp.float32)
    return opt_state._replace(hyperparams=hp)


def _step_key(cfg: TrainConfig):
    """What a compiled step depends on (not epochs / sizes: the schedule is injected)."""
    return (cfg.model_config, cfg.lidar, cfg.weight_decay, cfg.lr, cfg.crop, cfg.catalogue_fraction)


@functools.lru_cache(maxsize=8)
def _cached_steps(key):
    model_config, lidar, weight_decay, lr, crop, catalogue_fraction = key
    cfg = TrainConfig(model_override=model_config, lidar_channels=lidar.channels,
                      lidar_points_per_ring=lidar.points_per_ring, weight_decay=weight_decay, lr=lr, crop=crop,
                      catalogue_fraction=catalogue_fraction)
    optimizer = make_optimizer(cfg)
    net = second.SecondNet(model_config)

    @jax.jit
    def step(params, opt_state, keys):
        bev, targets = _batch(keys, lidar, model_config, crop, catalogue_fraction)

        def loss_fn(p):
            return detection_loss(net.apply(p, bev), targets)

        (loss, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, parts

    @jax.jit
    def eval_loss(params, keys):
        bev, targets = _batch(keys, lidar, model_config, catalogue_fraction=catalogue_fraction)
        return detection_loss(net.apply(params, bev), targets)[0]

    return optimizer, step, eval_loss


def make_train_step(cfg: TrainConfig):
    """(optimizer, jitted step(params, opt_state, keys (B, 2)) -> (params, opt_state, loss, parts)).

    Cached per model / lidar / optimiser settings, so repeated or resumed runs
    reuse one compilation.
    """
    optimizer, step, _ = _cached_steps(_step_key(cfg))
    return optimizer, step


def make_eval_loss(cfg: TrainConfig):
    """Jitted validation loss(params, keys (B, 2)) -> ()."""
    return _cached_steps(_step_key(cfg))[2]


def split_keys(cfg: TrainConfig):
    """(train_keys (num_train, 2), val_keys (num_val, 2)) of the dataset."""
    base = jax.random.PRNGKey(cfg.seed)
    k_tr, k_val = jax.random.split(jax.random.fold_in(base, 1))
    tr = jax.vmap(lambda i: jax.random.fold_in(k_tr, i))(jnp.arange(cfg.num_train))
    va = jax.vmap(lambda i: jax.random.fold_in(k_val, i))(jnp.arange(max(cfg.num_val, 1)))
    return tr, va[: cfg.num_val]


# ------------------------------------------------------------ cached dataset
#
# A SMALL scan has ~60 k points but only ~3 k occupied voxels (of 89,600), so a
# training set is stored as the occupied voxels of each scan: their flat index
# ``(ix · ny + iy) · nz + iz`` (int32, padded with ``nx · ny · nz``) and their
# mean offset (3), mean intensity and log(1 + count) (float16; occupancy is
# implied): ~60 kB a scan instead of 2.1 MB of dense BEV input. Targets are
# assigned on the fly from the stored boxes (so a mirrored sample gets its own).

CACHE_FILE = "dataset.npz"


def _sparse_sample(key, lidar, model_config, max_voxels: int, catalogue_fraction: float = 0.0):
    """One training sample as occupied voxels (see the comment above).

    Returns:
        idx (max_voxels,) int32, feat (max_voxels, 5) float16, count () int32,
        gt (G, 7), labelled (G,), ignored (G,).
    """
    pts, valid, gt, lab, ign, _ = data.make_sample(key, lidar, model_config, catalogue_fraction=catalogue_fraction)
    vox = second.voxelize(pts, valid, model_config).reshape(-1, model_config.num_voxel_features)
    total = vox.shape[0]
    occ = vox[:, 4] > 0
    (idx,) = jnp.nonzero(occ, size=max_voxels, fill_value=total)
    pad = idx >= total
    feat = vox[jnp.minimum(idx, total - 1)][:, jnp.asarray([0, 1, 2, 3, 5])]
    feat = jnp.where(pad[:, None], 0.0, feat)
    return idx.astype(jnp.int32), feat.astype(jnp.float16), jnp.sum(occ).astype(jnp.int32), gt, lab, ign


def dense_bev(idx: jax.Array, feat: jax.Array, flip: jax.Array, config: second.SecondConfig) -> jax.Array:
    """BEV input (nx, ny, nz · 6) of one cached sample, optionally mirrored left-right.

    Args:
        idx: (K,) int32 flat voxel indices (``nx · ny · nz`` = padding).
        feat: (K, 5) mean offset x, y, z, mean intensity, log(1 + count).
        flip: () bool: mirror y (cell iy → ny − 1 − iy, y offset → −y offset).
        config: detector configuration (static).

    Returns:
        The same array :func:`second.voxelize` gives for the (mirrored) scan,
        up to float16 rounding.
    """
    nx, ny, nz = config.grid_shape
    total = nx * ny * nz
    pad = idx >= total
    iz, iy, ix = idx % nz, (idx // nz) % ny, idx // (nz * ny)
    idx = jnp.where(pad, total, jnp.where(flip, (ix * ny + (ny - 1 - iy)) * nz + iz, idx))
    f = feat.astype(jnp.float32)
    f = f * jnp.where(flip, jnp.asarray([1.0, -1.0, 1.0, 1.0, 1.0]), 1.0)[None, :]
    vox = jnp.concatenate([f[:, :4], jnp.ones_like(f[:, :1]), f[:, 4:5]], axis=-1)
    vox = jnp.where(pad[:, None], 0.0, vox)
    dense = jnp.zeros((total + 1, config.num_voxel_features), jnp.float32).at[idx].set(vox)[:total]
    return dense.reshape(nx, ny, nz * config.num_voxel_features)


def flip_boxes(gt: jax.Array, flip: jax.Array) -> jax.Array:
    """(G, 7) boxes mirrored left-right (y → −y, θ → −θ) where ``flip`` (() bool)."""
    return jnp.where(flip, gt * jnp.asarray([1.0, -1.0, 1.0, 1.0, 1.0, 1.0, -1.0], gt.dtype)[None, :], gt)


@functools.lru_cache(maxsize=4)
def _sparse_fn(lidar, model_config, max_voxels, catalogue_fraction=0.0):
    return jax.jit(jax.vmap(lambda k: _sparse_sample(k, lidar, model_config, max_voxels, catalogue_fraction)))


def build_cache(cfg: TrainConfig, keys, chunk: int = 32, log=print) -> dict:
    """Generate the training set once (sparse voxels + boxes), as numpy arrays.

    Args:
        cfg: training settings (lidar, model range).
        keys: (N, 2) sample keys (the training split of :func:`split_keys`).
        chunk: scans per jitted call.
        log: printer of one-line messages.

    Returns:
        dict with idx (N, K) int32, feat (N, K, 5) float16, count (N,),
        gt (N, G, 7) float32, labelled / ignored (N, G) bool; K = the largest
        voxel count in the set (rounded up to 256).
    """
    mc = cfg.model_config
    nx, ny, nz = mc.grid_shape
    max_vox = max(nx * ny * nz // 4, 256)
    fn = _sparse_fn(cfg.lidar, mc, max_vox, cfg.catalogue_fraction)
    n = keys.shape[0]
    chunk = max(min(chunk, n), 1)
    parts = []
    t = time.time()
    for s in range(0, n, chunk):
        ks = keys[s : s + chunk]
        if ks.shape[0] < chunk:  # keep one compiled shape
            ks = jnp.concatenate([ks, jnp.tile(ks[:1], (chunk - ks.shape[0], 1))])
        out = jax.device_get(fn(ks))
        m = min(chunk, n - s)
        parts.append(tuple(np.asarray(a[:m]) for a in out))
        if (s // chunk) % 50 == 0:
            log(f"cache: {s + m}/{n} scans, {time.time() - t:.0f} s")
    idx, feat, count, gt, lab, ign = (np.concatenate(a) for a in zip(*parts))
    if int(count.max()) > max_vox:
        raise ValueError(f"a scan has {int(count.max())} occupied voxels, more than the cache's {max_vox}")
    k = int(min(max_vox, 256 * math.ceil(max(int(count.max()), 1) / 256)))
    return {"idx": idx[:, :k], "feat": feat[:, :k], "count": count, "gt": gt.astype(np.float32),
            "labelled": lab.astype(bool), "ignored": ign.astype(bool)}


def _cache_meta(cfg: TrainConfig) -> str:
    meta = {"num_train": cfg.num_train, "seed": cfg.seed, "lidar": [cfg.lidar_channels, cfg.lidar_points_per_ring],
            "model": cfg.model_config.to_dict(), "num_cars": data.NUM_CARS}
    if cfg.catalogue_fraction > 0:  # absent for uniform sizes, so caches of earlier versions stay valid
        meta["catalogue_fraction"] = cfg.catalogue_fraction
    return json.dumps(meta, sort_keys=True, default=float)


def load_or_build_cache(cfg: TrainConfig, out_dir: str, keys, log=print) -> dict:
    """The cached training set of ``cfg`` from ``out_dir/dataset.npz``, built (and saved) if absent or stale."""
    path = os.path.join(out_dir, CACHE_FILE)
    meta = _cache_meta(cfg)
    if os.path.exists(path):
        with np.load(path) as z:
            if str(z["meta"]) == meta:
                log(f"cache: loaded {path}")
                return {k: z[k] for k in z.files if k != "meta"}
        log(f"cache: {path} belongs to other settings, rebuilding")
    t = time.time()
    ds = build_cache(cfg, keys, log=log)
    log(f"cache: {keys.shape[0]} scans in {time.time() - t:.0f} s, K = {ds['idx'].shape[1]} voxels")
    os.makedirs(out_dir, exist_ok=True)
    tmp = path + ".tmp.npz"
    np.savez(tmp, meta=np.asarray(meta), **ds)
    os.replace(tmp, path)
    return ds


def _crop_offsets(key, gt, lab, model_config, crop, focus):
    """() int32 even offsets (ox, oy) of one sample's crop window (see ``TrainConfig.crop_focus``)."""
    nx, ny, _ = model_config.grid_shape
    cx, cy = crop
    k_u, k_f, k_c, k_j = jax.random.split(key, 4)
    ox = 2 * jax.random.randint(k_u, (), 0, (nx - cx) // 2 + 1)
    oy = 2 * jax.random.randint(jax.random.fold_in(k_u, 1), (), 0, (ny - cy) // 2 + 1)
    if focus <= 0.0:
        return ox, oy
    car = jax.random.categorical(k_c, jnp.where(lab, 0.0, -jnp.inf))
    vx, vy, _ = model_config.voxel_size
    jit_ = jax.random.uniform(k_j, (2,), minval=-0.25, maxval=0.25) * jnp.asarray([cx, cy], jnp.float32)
    fx = (gt[car, 0] - model_config.x_range[0]) / vx - cx / 2 + jit_[0]
    fy = (gt[car, 1] - model_config.y_range[0]) / vy - cy / 2 + jit_[1]
    fx = jnp.clip(2 * jnp.round(fx / 2), 0, nx - cx).astype(jnp.int32)
    fy = jnp.clip(2 * jnp.round(fy / 2), 0, ny - cy).astype(jnp.int32)
    use = (jax.random.uniform(k_f) < focus) & jnp.any(lab)
    return jnp.where(use, fx, ox), jnp.where(use, fy, oy)


def _cached_batch(key, idx, feat, gt, lab, ign, model_config, crop, flip, focus=0.0):
    """Batch of a cached set (inside jit): densify, mirror, assign, crop (one window per sample)."""
    b = idx.shape[0]
    k_flip, k_crop = jax.random.split(key)
    flips = jax.random.bernoulli(k_flip, 0.5, (b,)) if flip else jnp.zeros((b,), bool)
    bev = jax.vmap(lambda i, f, fl: dense_bev(i, f, fl, model_config))(idx, feat, flips)
    gt = jax.vmap(flip_boxes)(gt, flips)
    targets = jax.vmap(lambda g, l, i: assign_targets(g, l, i, model_config))(gt, lab, ign)
    if crop is None:
        return bev, targets
    nx, ny, _ = model_config.grid_shape
    a = model_config.num_anchors_per_cell
    cx, cy = crop
    ox, oy = jax.vmap(lambda k, g, l: _crop_offsets(k, g, l, model_config, crop, focus))(
        jax.random.split(k_crop, b), gt, lab)

    def cut_one(x, t, i, j):
        x = jax.lax.dynamic_slice(x, (i, j, 0), (cx, cy, x.shape[-1]))
        out = []
        for u in t:
            u = u.reshape(nx, ny, a, *u.shape[1:])
            u = jax.lax.dynamic_slice(u, (i, j) + (0,) * (u.ndim - 2), (cx, cy) + u.shape[2:])
            out.append(u.reshape(cx * cy * a, *u.shape[3:]))
        return x, tuple(out)

    return jax.vmap(cut_one)(bev, targets, ox, oy)


@functools.lru_cache(maxsize=8)
def _cached_data_step(key):
    model_config, lidar, weight_decay, lr, crop, flip, focus = key
    cfg = TrainConfig(model_override=model_config, lidar_channels=lidar.channels,
                      lidar_points_per_ring=lidar.points_per_ring, weight_decay=weight_decay, lr=lr, crop=crop)
    optimizer = make_optimizer(cfg)
    net = second.SecondNet(model_config)

    @jax.jit
    def step(params, opt_state, key, idx, feat, gt, lab, ign):
        bev, targets = _cached_batch(key, idx, feat, gt, lab, ign, model_config, crop, flip, focus)

        def loss_fn(p):
            return detection_loss(net.apply(p, bev), targets)

        (loss, parts), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, parts

    return optimizer, step


def make_cached_train_step(cfg: TrainConfig):
    """(optimizer, jitted step(params, opt_state, key, idx (B, K), feat (B, K, 5), gt (B, G, 7),
    labelled (B, G), ignored (B, G)) -> (params, opt_state, loss, parts)) on a cached set."""
    return _cached_data_step((cfg.model_config, cfg.lidar, cfg.weight_decay, cfg.lr, cfg.crop, cfg.flip,
                              float(cfg.crop_focus)))


# ---------------------------------------------------------------- checkpoint


def _ckpt_path(out_dir):
    return os.path.join(out_dir, "checkpoint.msgpack")


def save_checkpoint(out_dir, state: dict) -> None:
    """Atomically write the training state (flax serialization)."""
    os.makedirs(out_dir, exist_ok=True)
    tmp = _ckpt_path(out_dir) + ".tmp"
    with open(tmp, "wb") as f:
        f.write(serialization.msgpack_serialize(serialization.to_state_dict(jax.device_get(state))))
    os.replace(tmp, _ckpt_path(out_dir))


def _save_if_best(out_dir, params, hist, best_loss):
    """Keep ``best_params.msgpack``: the parameters at the lowest 100-step mean training loss so far
    (a safety net against a late divergence)."""
    recent = hist["train_loss"][-100:]
    if len(recent) < 20:
        return best_loss
    m = float(np.mean(recent))
    if m < best_loss:
        with open(os.path.join(out_dir, "best_params.msgpack"), "wb") as f:
            f.write(serialization.to_bytes(jax.device_get(params)))
        return m
    return best_loss


def load_checkpoint(out_dir, template: dict):
    """The saved state restored into ``template``'s structure, or None."""
    path = _ckpt_path(out_dir)
    if not os.path.exists(path):
        return None
    with open(path, "rb") as f:
        raw = serialization.msgpack_restore(f.read())
    hist = raw.pop("history", {})
    state = serialization.from_state_dict({k: v for k, v in template.items() if k != "history"}, raw)
    def as_list(v):  # a list is stored as a dict with keys "0", "1", …: restore numeric order
        if isinstance(v, dict):
            return [float(v[k]) for k in sorted(v, key=int)]
        return [float(x) for x in v]

    state["history"] = {k: as_list(v) for k, v in hist.items()}
    return state


# --------------------------------------------------------------- evaluation


GOAL_VIEWS = {
    # issue 6 goal: unoccluded cars within 40 m (others ignored)
    "goal_unoccluded_40m": {"max_distance": 40.0, "unoccluded_only": True},
    # every labelled car at its KITTI level
    "all": {},
}


def evaluate(params, model_config: second.SecondConfig, keys, lidar: lidar_mjx.LidarConfig,
             views: dict | None = None, batch_size: int = 16, num_cars: int = data.NUM_CARS,
             catalogue_fraction: float = 0.0) -> dict:
    """AP_R40 of a parameter set on generated held-out scans.

    Ground-truth levels come from :func:`metrics.box_levels` (virtual KITTI
    camera at the lidar, lidar visibility from :func:`detector_data.visibility`);
    a car that is not labelled (absent, outside the range, < 5 points) has
    level 3. Each *view* may further set ``max_distance`` (cars farther than
    that planar distance → level 3) and ``unoccluded_only`` (cars with
    occlusion level > 0 → level 3); level-3 cars are ignored (neither a miss
    nor, when detected, a false positive).

    Args:
        params: detector parameters; model_config: their configuration.
        keys: (V, 2) held-out keys.
        lidar: lidar configuration.
        views: name → filter dict (default :data:`GOAL_VIEWS`).
        batch_size: scans per jitted call.
        num_cars: car slots per layout.
        catalogue_fraction: share of catalogue cars in the held-out layouts
            (:func:`croa_jax.detector_data.random_layout`; 0: uniform sizes,
            the held-out set of every recorded result).

    Returns:
        name → dict with AP_R40 (BEV and 3D; easy / moderate / hard) and counts.
    """
    views = GOAL_VIEWS if views is None else views
    cam = metrics.VirtualCamera(position=(0.0, 0.0, float(lidar.mount_height)))
    extent = data.layout_extent(model_config)

    @jax.jit
    def run(ks):
        def one(k):
            k_layout, k_scan = jax.random.split(k)
            cars, present = data.random_layout(k_layout, num_cars, *extent, catalogue_fraction)
            pts, valid, npts = data.scan_layout(k_scan, cars, lidar)
            vis = data.visibility(k_scan, cars, present, lidar, npts)
            det = second._detect_jit.__wrapped__(params, pts, valid, model_config)
            lv = metrics.box_levels(cars, vis, cam)
            lab = present & data.in_range(cars.center, model_config) & (npts >= data.MIN_POINTS)
            return det, data.boxes_to_array(cars), lv, lab, present, vis

        return jax.lax.map(one, ks)

    frames = []
    for s in range(0, keys.shape[0], batch_size):
        det, gt, lv, lab, present, vis = jax.device_get(run(keys[s : s + batch_size]))
        for i in range(gt.shape[0]):
            frames.append((jax.tree_util.tree_map(lambda a: a[i], det), gt[i], np.where(lab[i], lv[i], 3),
                           present[i], vis[i]))
    dets = [{"boxes": d.boxes, "scores": d.scores, "valid": d.valid} for d, *_ in frames]
    results = {}
    for name, view in views.items():
        gts = []
        for _, g, level, present, vis in frames:
            level = level.copy()
            if view.get("max_distance") is not None:
                level = np.where(np.hypot(g[:, 0], g[:, 1]) <= view["max_distance"], level, 3)
            if view.get("unoccluded_only"):
                level = np.where(np.asarray(metrics.occlusion_level(vis)) == 0, level, 3)
            gts.append({"boxes": Box(center=g[:, :3], size=g[:, 3:6], yaw=g[:, 6]), "levels": level,
                        "valid": present})
        out = {"num_scans": int(keys.shape[0]),
               "num_gt_easy": int(sum(np.sum(g["levels"] <= 0) for g in gts)),
               "num_gt_moderate": int(sum(np.sum(g["levels"] <= 1) for g in gts)),
               "num_gt_hard": int(sum(np.sum(g["levels"] <= 2) for g in gts))}
        for mode in ("bev", "3d"):
            for diff in ("easy", "moderate", "hard"):
                out[f"ap_{mode}_{diff}"] = metrics.ap_r40(dets, gts, diff, 0.7, mode)
        results[name] = out
    return results


def heldout_keys(seed: int, n: int) -> jax.Array:
    """(n, 2) evaluation keys, disjoint from both training and validation splits."""
    k = jax.random.fold_in(jax.random.PRNGKey(seed), 777)
    return jax.vmap(lambda i: jax.random.fold_in(k, i))(jnp.arange(n))


# -------------------------------------------------------------------- train


def plot_losses(history: dict, path: str) -> None:
    """Loss curve PNG (matplotlib imported lazily)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    tr = np.asarray(history.get("train_loss", []))
    if tr.size:
        k = max(tr.size // 50, 1)
        sm = np.convolve(tr, np.ones(k) / k, mode="valid")
        ax.plot(np.arange(sm.size) + k - 1, sm, label="train (moving average)")
    va = history.get("val_loss", [])
    if va:
        spe = max(len(tr) // max(len(va), 1), 1)
        ax.plot(spe * (np.arange(len(va)) + 1), va, "o-", label="validation")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def train(cfg: TrainConfig, out_dir: str, resume: bool = True, progress: bool = True,
          time_limit_s: float | None = None, time_budget_s: float | None = None,
          checkpoint_every_s: float | None = 300.0, log=print) -> dict:
    """Train (or resume) a detector; checkpoints and the loss curve go to ``out_dir``.

    Args:
        cfg: training settings.
        out_dir: folder of ``checkpoint.msgpack``, ``loss.png``, ``weights.msgpack/json``.
        resume: continue from an existing checkpoint.
        progress: show a tqdm progress bar.
        time_limit_s: interrupt (after a checkpoint, resumable) when this run's wall time is exceeded.
        time_budget_s: total training wall time (over resumed runs): the
            learning-rate schedule anneals by ``max(step / total, time / budget)``
            and training ends when either reaches 1.
        checkpoint_every_s: also checkpoint inside an epoch this often (a
            resumed run continues mid-epoch: the epoch's order is a function of
            the epoch index).
        log: printer of one-line messages.

    Returns:
        A record dict (steps, epochs, losses, time, machine).
    """
    from tqdm import tqdm

    model_config = cfg.model_config
    key = jax.random.PRNGKey(cfg.seed)
    if cfg.init_weights is not None:
        init_config, params = second.load_weights(cfg.init_weights)
        if init_config != model_config:
            raise ValueError(f"init_weights {cfg.init_weights!r} belong to another model configuration "
                             f"({init_config}) than the one trained ({model_config})")
        log(f"initialised from {cfg.init_weights}")
    else:
        params = second.init_params(jax.random.fold_in(key, 0), model_config)
    if cfg.cache:
        optimizer, cached_step_fn = make_cached_train_step(cfg)
    else:
        optimizer, step_fn = make_train_step(cfg)
    opt_state = optimizer.init(params)
    state = {"params": params, "opt_state": opt_state, "step": 0,
             "history": {"train_loss": [], "val_loss": [], "epoch_time": []}}
    if resume:
        restored = load_checkpoint(out_dir, state)
        if restored is not None:
            state = restored
            log(f"resumed from step {int(state['step'])}")
    train_keys, val_keys = split_keys(cfg)
    val_fn = make_eval_loss(cfg)
    cache_time = 0.0
    if cfg.cache:
        t_c = time.time()
        ds = load_or_build_cache(cfg, out_dir, train_keys, log)
        ds_fields = [ds[k] for k in ("idx", "feat", "gt", "labelled", "ignored")]
        cache_time = time.time() - t_c
        aug_key = jax.random.fold_in(key, 2000)
    spe = cfg.steps_per_epoch
    total = cfg.epochs * spe
    t0 = time.time()
    params, opt_state, step = state["params"], state["opt_state"], int(state["step"])
    hist = state["history"]
    prev_time = float(np.sum(hist["epoch_time"]))
    t_ckpt = time.time()
    best_loss = np.inf
    bar = tqdm(total=total, initial=step, disable=not progress, desc="train", dynamic_ncols=True)
    stopped = False
    while step < total:
        epoch = step // spe
        perm = np.asarray(jax.random.permutation(jax.random.fold_in(key, 1000 + epoch), cfg.num_train))
        t_ep = time.time()
        while step < total and step // spe == epoch:
            i = step % spe
            idx = perm[i * cfg.batch_size : (i + 1) * cfg.batch_size]
            if idx.size < cfg.batch_size:  # wrap (num_train < batch_size)
                idx = np.resize(perm, cfg.batch_size)
            elapsed = prev_time + time.time() - t0
            progress = step / total
            if time_budget_s is not None:
                progress = max(progress, elapsed / time_budget_s)
                if progress >= 1.0:
                    break
            opt_state = _set_lr(opt_state, onecycle_lr(progress, cfg.lr))
            if cfg.cache:
                params, opt_state, loss, parts = cached_step_fn(
                    params, opt_state, jax.random.fold_in(aug_key, step), *(a[idx] for a in ds_fields))
            else:
                params, opt_state, loss, parts = step_fn(params, opt_state, train_keys[idx])
            hist["train_loss"].append(float(loss))
            step += 1
            bar.update(1)
            if checkpoint_every_s is not None and time.time() - t_ckpt > checkpoint_every_s:
                hist["epoch_time"].append(time.time() - t_ep)  # time so far, so a resume keeps the budget
                save_checkpoint(out_dir, {"params": params, "opt_state": opt_state, "step": step, "history": hist})
                best_loss = _save_if_best(out_dir, params, hist, best_loss)
                t_ep = t_ckpt = time.time()
            bar.set_postfix(loss=f"{float(loss):.3f}", cls=f"{float(parts['cls']):.3f}",
                            loc=f"{float(parts['loc']):.3f}")
        if cfg.num_val:
            vl = [float(val_fn(params, val_keys[s : s + cfg.batch_size]))
                  for s in range(0, min(cfg.num_val, 4 * cfg.batch_size), cfg.batch_size)]
            hist["val_loss"].append(float(np.mean(vl)))
        hist["epoch_time"].append(time.time() - t_ep)
        save_checkpoint(out_dir, {"params": params, "opt_state": opt_state, "step": step, "history": hist})
        best_loss = _save_if_best(out_dir, params, hist, best_loss)
        log(f"epoch {epoch + 1}/{cfg.epochs} step {step} train {np.mean(hist['train_loss'][-spe:]):.4f}"
            + (f" val {hist['val_loss'][-1]:.4f}" if cfg.num_val else ""))
        if time_budget_s is not None and prev_time + time.time() - t0 >= time_budget_s:
            break
        if time_limit_s is not None and time.time() - t0 > time_limit_s:
            stopped = step < total
            break
    bar.close()
    try:
        plot_losses(hist, os.path.join(out_dir, "loss.png"))
    except ImportError:  # matplotlib is optional
        pass
    record = {
        "train_config": {k: v for k, v in dataclasses.asdict(cfg).items() if k != "model_override"},
        "steps": step,
        "epochs_done": step / spe,
        "finished": not stopped,
        "final_train_loss": float(np.mean(hist["train_loss"][-min(spe, 50):])) if hist["train_loss"] else None,
        "val_loss": hist["val_loss"][-1] if hist["val_loss"] else None,
        "train_time_s_this_run": time.time() - t0,
        "train_time_s_total": float(np.sum(hist["epoch_time"])),
        "cache_time_s_this_run": cache_time,
        "samples_seen": step * cfg.batch_size,
        "machine": f"{platform.node()} {platform.machine()} jax {jax.__version__} {jax.devices()[0].device_kind}",
    }
    second.save_weights(os.path.join(out_dir, "weights"), params, model_config, record)
    return {"params": params, "record": record, "history": hist}


def _eval_only(prefix: str, n: int, catalogue: bool = False) -> int:
    model_config, params = second.load_weights(prefix)
    with open(prefix + ".json") as f:
        meta = json.load(f)
    rec = meta.get("record", {})
    tc = rec.get("train_config", {})
    lidar = lidar_mjx.LidarConfig(channels=tc.get("lidar_channels", 64),
                                  points_per_ring=tc.get("lidar_points_per_ring", 2048))
    t = time.time()
    keys = heldout_keys(int(tc.get("seed", 0)), n)
    ev = evaluate(params, model_config, keys, lidar)
    rec["eval"] = ev
    if catalogue:
        ev = {"eval": ev, "eval_catalogue": evaluate(params, model_config, keys, lidar, catalogue_fraction=1.0)}
        rec["eval_catalogue"] = ev["eval_catalogue"]
    else:
        ev = {"eval": ev}
    rec["eval_time_s"] = time.time() - t
    rec["eval_machine"] = f"{platform.node()} {platform.machine()} jax {jax.__version__} {jax.devices()[0].device_kind}"
    second.save_weights(prefix, params, model_config, rec)
    print(json.dumps(ev))
    return 0


def main(argv=None) -> int:
    """CLI: ``croa-jax train-detector [options]``."""
    p = argparse.ArgumentParser(prog="croa-jax train-detector", description=__doc__.split("\n")[0])
    p.add_argument("--model", default="small", choices=["small", "large"])
    p.add_argument("--num-train", type=int, default=2000)
    p.add_argument("--num-val", type=int, default=200)
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=1.5e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--crop", type=int, nargs=2, default=None, metavar=("CX", "CY"),
                   help="train on random CX × CY-cell BEV windows (cheaper steps on a CPU)")
    p.add_argument("--cache", action="store_true",
                   help="generate the training scans once (sparse voxels, OUT/dataset.npz) and reuse them every epoch")
    p.add_argument("--flip", action="store_true", help="with --cache: random left-right mirror augmentation")
    p.add_argument("--crop-focus", type=float, default=0.0, metavar="P",
                   help="with --cache and --crop: probability that a crop window is centred on a labelled car")
    p.add_argument("--catalogue-fraction", type=float, default=0.0, metavar="P",
                   help="share of training cars that are the scenarios' vehicle models (target, obstacle, ego "
                        "car) instead of independent uniform sizes (default 0)")
    p.add_argument("--points-per-ring", type=int, default=2048,
                   help="lidar azimuth resolution of the training scans (default 2048, the sensor's; "
                        "croa-jax evaluate scans with 1024)")
    p.add_argument("--init-weights", default=None, metavar="WEIGHTS_PREFIX",
                   help="start from these weights (fine-tuning) instead of a random initialisation")
    p.add_argument("--out", default="runs/detector", help="output folder (checkpoints, loss.png, weights)")
    p.add_argument("--no-resume", action="store_true", help="ignore an existing checkpoint")
    p.add_argument("--time-limit", type=float, default=None, help="interrupt after this many seconds (resumable)")
    p.add_argument("--time-budget", type=float, default=None,
                   help="total training seconds: the schedule anneals by time and training ends at the budget")
    p.add_argument("--eval-scans", type=int, default=300, help="held-out scans for the final AP (0: skip)")
    p.add_argument("--install", action="store_true",
                   help="copy the final weights into croa_jax/weights/ as the shipped detector")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--eval-catalogue", action="store_true",
                   help="also report the held-out AP on layouts of catalogue cars only")
    p.add_argument("--eval-only", default=None, metavar="WEIGHTS_PREFIX",
                   help="only evaluate weights (prefix of .msgpack/.json) and add the result to their JSON")
    args = p.parse_args(argv)
    if args.eval_only:
        return _eval_only(args.eval_only, args.eval_scans, args.eval_catalogue)
    cfg = TrainConfig(model=args.model, num_train=args.num_train, num_val=args.num_val, epochs=args.epochs,
                      batch_size=args.batch_size, lr=args.lr, seed=args.seed,
                      crop=tuple(args.crop) if args.crop else None, cache=args.cache, flip=args.flip,
                      crop_focus=args.crop_focus, catalogue_fraction=args.catalogue_fraction,
                      lidar_points_per_ring=args.points_per_ring, init_weights=args.init_weights)
    out = train(cfg, args.out, resume=not args.no_resume, progress=not args.no_progress,
                time_limit_s=args.time_limit, time_budget_s=args.time_budget)
    record = out["record"]
    record["command"] = "croa-jax train-detector " + " ".join(sys.argv[1:] if argv is None else argv)
    if args.eval_scans > 0:
        t = time.time()
        keys = heldout_keys(cfg.seed, args.eval_scans)
        record["eval"] = evaluate(out["params"], cfg.model_config, keys, cfg.lidar)
        if args.eval_catalogue:
            record["eval_catalogue"] = evaluate(out["params"], cfg.model_config, keys, cfg.lidar,
                                                catalogue_fraction=1.0)
        record["eval_time_s"] = time.time() - t
        record["eval_machine"] = record["machine"]
        print(json.dumps({k: record[k] for k in ("eval", "eval_catalogue") if k in record}))
    prefix = os.path.join(args.out, "weights")
    second.save_weights(prefix, out["params"], cfg.model_config, record)
    if args.install:
        second.save_weights(os.path.join(second.WEIGHTS_DIR, f"second_{cfg.model}"), out["params"],
                            cfg.model_config, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
