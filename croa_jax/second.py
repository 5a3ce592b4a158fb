"""A SECOND-style 3D car detector in Flax (linen) (SPEC §8; Yan et al. 2018).

Notation. Every coordinate is in the *ego frame* of the scan
(:mod:`croa_jax.lidar_mjx`): origin on the ground below the ego body centre,
x forward, y left, z up; the lidar is at ``(0, 0, 1.9)``. A box is
``b = (x, y, z, l, w, h, θ)`` (z = height of the box centre); detections are
returned in this frame. An *anchor* ``a`` is a box of the same layout.

Pipeline (after OpenPCDet's ``second.yaml``, scaled for CPU inference):

1. **Voxelisation** (:func:`voxelize`). The point-cloud range
   ``x ∈ [0, 64)``, ``y ∈ [−16, 16)``, ``z ∈ [−0.2, 2.6)`` m is cut into
   voxels of 0.4 × 0.4 × 0.4 m (160 × 80 × 7). Forward-only is enough for
   the evaluation (the target is at most ~55 m ahead, the obstacles within
   ±10 m of the ego lane); z covers the ground (a visible-ground bin is an
   occlusion cue) and cars up to 2.6 m. Points are scattered with
   :func:`jax.ops.segment_sum`; the *mean voxel feature* (SECOND's
   ``MeanVFE``) is the mean of (x, y, z, intensity), stored as offsets from
   the voxel centre in voxel units, plus occupancy and ``log(1 + count)``.
   Points outside the range, NaN / inf points and points masked invalid are
   dropped, so an empty or garbage scan gives an all-zero grid (and no
   detection), never a crash.
2. **Middle extractor**: *height bins as channels*. The 7 height bins × 6
   features are stacked into 42 channels of a 160 × 80 BEV map and mixed by a
   1 × 1 convolution (a dense layer per BEV cell). SECOND's sparse 3D
   convolutions (emulated densely with occupancy masks) would cost
   160·80·7·27·C² MACs per layer — about 0.9 GMAC at C = 16, over the whole
   CPU budget of the evaluation loop (≤ 20 ms per scan on 2 cores); the
   height is only 7 voxels, so folding it into channels (as PointPillars /
   PIXOR do) keeps the vertical structure at 1/50 of the cost.
3. **BEV backbone** (SECOND's RPN): block 1 at stride 1 and block 2 at
   stride 2 (3 × 3 convolutions + ReLU), block 1 upsampled by a 1 × 1
   convolution, block 2 by a 2 × 2 transposed convolution of stride 2, then
   concatenated.
4. **Anchor head** for cars: at every BEV cell centre two anchors of size
   3.9 × 1.6 × 1.56 m standing on the ground (z = 0.78), yaw 0 and π/2; 1 × 1
   convolutions give per anchor a class logit, the 7 residuals and 2
   direction logits.
5. **Residual box coding** (SECOND eq. 1; OpenPCDet ``ResidualCoder``):
   ``d_a = √(l_a² + w_a²)``, ``x_t = (x_g − x_a)/d_a``, ``y_t = (y_g −
   y_a)/d_a``, ``z_t = (z_g − z_a)/h_a``, ``l_t = log(l_g/l_a)`` (same for w,
   h), ``θ_t = θ_g − θ_a``. The regression loss uses the sine-error trick
   (``sin(θ_p − θ_t)``), so the heading is only known modulo π; the 2-bin
   direction classifier (bins of ``θ − π/4`` modulo 2π) fixes the sign:
   ``θ = ((θ_p − π/4) mod π) + π/4 + π · bin``.
6. **Decoding and rotated NMS** (:func:`decode`): the ``pre_nms`` highest
   scores are decoded, greedy NMS with the exact rotated BEV IoU of
   :mod:`croa_jax.metrics` (threshold ``nms_iou``; only the
   ``K (K − 1) / 2`` pairs i < j a greedy pass reads are computed, and the
   pass is unrolled over the K = ``pre_nms`` candidates), and the
   ``max_detections`` best survivors are returned with a ``valid`` mask
   (score ≥ ``score_threshold`` and not suppressed). At inference
   (:func:`detect`) the box and direction heads run only at the cells of
   the ``pre_nms`` selected anchors (``SecondNet(select=...)``): the
   dense box / direction maps are what training needs, decoding reads 48
   of their 25,600 anchors.

Interfaces: :func:`load_pretrained` returns ``(SecondConfig, params)`` of the
shipped weights (``croa_jax/weights/second_small.msgpack`` and its JSON
record); :func:`detect` runs one scan (``jax.vmap`` it for batches) and
returns :class:`Detections` with fixed shapes, in the ego frame.
:func:`detect_batch` runs a batch in one compiled :func:`jax.lax.map` (the
fastest form on a CPU: ~15 ms a scan on the loaded 2-core machine, against
~45 ms a scan for a wide ``vmap``; ``benchmarks/bench_detector.py``).

Input: ``points, valid = lidar_mjx.to_point_cloud(scan)`` ((R, 4), (R,)),
then ``detect(params, points, config, valid)``. Detection scores come from
a focal-loss classifier and are therefore modest (a clearly visible car
scores ~0.4–0.9); use them for ranking (AP), not as probabilities.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct

from croa_jax import metrics
from croa_jax.types import Box, Tracer

WEIGHTS_DIR = os.path.join(os.path.dirname(__file__), "weights")
DEFAULT_WEIGHTS = "second_small"

__all__ = [
    "Detections",
    "SecondConfig",
    "SecondNet",
    "SMALL",
    "LARGE",
    "anchors",
    "decode",
    "detect",
    "detect_batch",
    "encode_boxes",
    "decode_boxes",
    "init_params",
    "load_pretrained",
    "load_weights",
    "save_weights",
    "voxelize",
]


@dataclasses.dataclass(frozen=True)
class SecondConfig:
    """Detector hyper-parameters (hashable: a static argument of ``jit``).

    Attributes:
        x_range, y_range, z_range: point-cloud range (min, max) in metres, ego frame.
        voxel_size: (vx, vy, vz) in metres; the ranges must be multiples of it.
        mid_channels: channels after the height-as-channels 1 × 1 mixing.
        block1_layers, block1_channels: SECOND backbone block 1 (stride 1).
        block2_layers, block2_channels: block 2 (stride 2).
        up_channels: channels of each upsampled branch (concatenated: 2×).
        anchor_size: (l, w, h) of the car anchor.
        anchor_z: anchor centre height (ground at 0: h / 2).
        anchor_rotations: anchor yaws in radians.
        dir_offset: direction-bin offset (OpenPCDet's 0.78539).
        pre_nms: number of top-scoring anchors decoded before NMS.
        max_detections: fixed number of returned detections.
        nms_iou: rotated BEV IoU above which a lower-scored box is suppressed.
        score_threshold: minimum score of a valid detection.
    """

    x_range: tuple = (0.0, 64.0)
    y_range: tuple = (-16.0, 16.0)
    z_range: tuple = (-0.2, 2.6)
    voxel_size: tuple = (0.4, 0.4, 0.4)
    mid_channels: int = 32
    block1_layers: int = 1
    block1_channels: int = 32
    block2_layers: int = 2
    block2_channels: int = 64
    up_channels: int = 32
    anchor_size: tuple = (3.9, 1.6, 1.56)
    anchor_z: float = 0.78
    anchor_rotations: tuple = (0.0, math.pi / 2)
    dir_offset: float = math.pi / 4
    pre_nms: int = 48
    max_detections: int = 32
    nms_iou: float = 0.1
    score_threshold: float = 0.05

    def __post_init__(self):
        for name in ("x_range", "y_range", "z_range"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"SecondConfig.{name} must be a finite (min, max) with min < max, got {(lo, hi)}")
        if len(self.voxel_size) != 3 or any(v <= 0 for v in self.voxel_size):
            raise ValueError(f"SecondConfig.voxel_size must be 3 positive numbers, got {self.voxel_size}")
        for (lo, hi), v, name in zip((self.x_range, self.y_range, self.z_range), self.voxel_size, "xyz"):
            n = (hi - lo) / v
            if abs(n - round(n)) > 1e-6:
                raise ValueError(f"the {name} range {hi - lo} m is not a multiple of the voxel size {v}")
        nx, ny, _ = self.grid_shape
        if nx % 2 or ny % 2:
            raise ValueError(f"the BEV grid {nx} × {ny} must have even sides (block 2 has stride 2)")
        for name in ("mid_channels", "block1_layers", "block1_channels", "block2_layers", "block2_channels",
                     "up_channels", "pre_nms", "max_detections"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"SecondConfig.{name} must be ≥ 1, got {getattr(self, name)}")
        if self.max_detections > self.pre_nms:
            raise ValueError("max_detections must be ≤ pre_nms")
        if len(self.anchor_size) != 3 or any(v <= 0 for v in self.anchor_size):
            raise ValueError(f"anchor_size must be 3 positive numbers, got {self.anchor_size}")
        if not 0.0 <= self.nms_iou <= 1.0 or not 0.0 <= self.score_threshold < 1.0:
            raise ValueError("nms_iou must be in [0, 1] and score_threshold in [0, 1)")

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        """(nx, ny, nz) voxel counts."""
        return tuple(
            int(round((hi - lo) / v))
            for (lo, hi), v in zip((self.x_range, self.y_range, self.z_range), self.voxel_size)
        )

    @property
    def num_anchors_per_cell(self) -> int:
        return len(self.anchor_rotations)

    @property
    def num_anchors(self) -> int:
        nx, ny, _ = self.grid_shape
        return nx * ny * self.num_anchors_per_cell

    @property
    def num_voxel_features(self) -> int:
        return 6

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SecondConfig":
        fields = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in fields})


#: the default, CPU-friendly configuration.
SMALL = SecondConfig()
#: a larger configuration (more channels and layers) for GPU use.
LARGE = SecondConfig(mid_channels=64, block1_layers=3, block1_channels=64, block2_layers=4,
                     block2_channels=128, up_channels=64)


@struct.dataclass
class Detections:
    """Fixed-size detections of one scan (leading batch dimensions under vmap).

    Attributes:
        boxes: Box with leading (M,), ego frame, M = config.max_detections.
        scores: (M,) in [0, 1], descending among the valid ones.
        valid: (M,) bool.
    """

    boxes: Box
    scores: jax.Array
    valid: jax.Array


# --------------------------------------------------------------------- voxels


def voxelize(points: jax.Array, valid: jax.Array, config: SecondConfig) -> jax.Array:
    """Mean-feature voxel grid of one scan, height bins folded into channels.

    Args:
        points: (N, 4) x, y, z, intensity in the ego frame.
        valid: (N,) bool mask of returned points.
        config: detector configuration (static).

    Returns:
        (nx, ny, nz · 6) BEV input: per height bin the mean point offset from
        the voxel centre (3, in voxel units), mean intensity, occupancy and
        log(1 + count). Zero where a voxel is empty.
    """
    nx, ny, nz = config.grid_shape
    lo = jnp.asarray([config.x_range[0], config.y_range[0], config.z_range[0]], points.dtype)
    vs = jnp.asarray(config.voxel_size, points.dtype)
    finite = jnp.all(jnp.isfinite(points), axis=-1)
    ok = valid & finite
    xyz = jnp.where(ok[:, None], points[:, :3], 0.0)
    inten = jnp.where(ok, points[:, 3], 0.0)
    idx_f = jnp.floor((xyz - lo[None, :]) / vs[None, :])
    dims = jnp.asarray([nx, ny, nz], points.dtype)
    inside = ok & jnp.all((idx_f >= 0) & (idx_f < dims[None, :]), axis=-1)
    idx = jnp.where(inside[:, None], idx_f, 0).astype(jnp.int32)
    total = nx * ny * nz
    seg = jnp.where(inside, (idx[:, 0] * ny + idx[:, 1]) * nz + idx[:, 2], total)
    # per-point offset from its voxel centre in voxel units, so the voxel mean needs no centre table
    offset = jnp.where(inside[:, None], (xyz - lo[None, :]) / vs[None, :] - idx_f - 0.5, 0.0)
    feats = jnp.concatenate([offset, inten[:, None], jnp.ones_like(inten)[:, None]], axis=-1)
    sums = jax.ops.segment_sum(feats, seg, num_segments=total + 1)[:total]  # (total, 5)
    count = sums[:, 4:5]
    mean = sums[:, :4] / jnp.maximum(count, 1.0)
    occ = (count > 0).astype(points.dtype)
    vox = jnp.concatenate([mean, occ, jnp.log1p(count)], axis=-1)
    return vox.reshape(nx, ny, nz * config.num_voxel_features)


# ---------------------------------------------------------------------- model


class SecondNet(nn.Module):
    """Middle extractor (height as channels) + SECOND BEV backbone + anchor head.

    Call on a (nx, ny, C_in) BEV input (or a batch (B, nx, ny, C_in)); returns
    per-cell maps: cls (…, nx, ny, A), box (…, nx, ny, A, 7), dir (…, nx, ny, A, 2).
    """

    config: SecondConfig

    @nn.compact
    def __call__(self, bev: jax.Array, select=None):
        """Run the network.

        Args:
            bev: (nx, ny, C_in) BEV input (or a batch (B, nx, ny, C_in) when
                ``select`` is None).
            select: None (train / dense form), or a static callable
                ``select(cls (nx, ny, A)) -> (K,) int32`` flat anchor indices
                (``(i ny + j) A + a``) of one scan (``bev`` unbatched). Then
                the box and direction heads (1 × 1 convolutions) run only at
                those K anchors' cells instead of at all nx · ny cells — what
                inference needs, since only the ``pre_nms`` best anchors are
                decoded; same parameters, same values up to float rounding.

        Returns:
            ``select`` None: cls (…, nx, ny, A), box (…, nx, ny, A, 7), dir (…, nx, ny, A, 2).
            ``select`` given: cls (nx, ny, A), the (K,) selected indices, box (K, 7), dir (K, 2)
            (the heads' outputs at the selected anchors).
        """
        cfg = self.config
        a = cfg.num_anchors_per_cell
        single = bev.ndim == 3
        if select is not None and not single:
            raise ValueError("SecondNet(select=...) takes one scan (nx, ny, C_in); vmap it for batches")
        x = bev[None] if single else bev
        conv = functools.partial(nn.Conv, kernel_init=nn.initializers.kaiming_normal())
        x = nn.relu(conv(cfg.mid_channels, (1, 1), name="mid")(x))
        x1 = x
        for i in range(cfg.block1_layers):
            x1 = nn.relu(conv(cfg.block1_channels, (3, 3), padding="SAME", name=f"block1_{i}")(x1))
        x2 = nn.relu(conv(cfg.block2_channels, (3, 3), strides=(2, 2), padding="SAME", name="block2_0")(x1))
        for i in range(1, cfg.block2_layers):
            x2 = nn.relu(conv(cfg.block2_channels, (3, 3), padding="SAME", name=f"block2_{i}")(x2))
        u1 = nn.relu(conv(cfg.up_channels, (1, 1), name="up1")(x1))
        u2 = nn.relu(
            nn.ConvTranspose(cfg.up_channels, (2, 2), strides=(2, 2), name="up2",
                             kernel_init=nn.initializers.kaiming_normal())(x2)
        )
        f = jnp.concatenate([u1, u2], axis=-1)
        prior = -math.log((1 - 0.01) / 0.01)  # focal-loss prior p = 0.01 (RetinaNet)
        cls = nn.Conv(a, (1, 1), name="cls", kernel_init=nn.initializers.normal(0.01),
                      bias_init=nn.initializers.constant(prior))(f)
        box_head = nn.Conv(a * 7, (1, 1), name="box", kernel_init=nn.initializers.normal(0.01))
        dir_head = nn.Conv(a * 2, (1, 1), name="dir", kernel_init=nn.initializers.normal(0.01))
        if select is not None:
            cls = cls[0]
            top = select(cls)
            cell, anchor = top // a, top % a
            # the K selected cells as a K × 1 image: the same 1 × 1 convolutions, at K cells only
            flat = lambda t: t[0].reshape(-1, t.shape[-1])[cell]  # noqa: E731
            f_top = jnp.concatenate([flat(u1), flat(u2)], axis=-1)[:, None, :]
            box = box_head(f_top)[:, 0].reshape(-1, a, 7)
            dirs = dir_head(f_top)[:, 0].reshape(-1, a, 2)
            rows = jnp.arange(top.shape[0])
            return cls, top, box[rows, anchor], dirs[rows, anchor]
        box = box_head(f)
        dirs = dir_head(f)
        shp = cls.shape[:3]
        box = box.reshape(*shp, a, 7)
        dirs = dirs.reshape(*shp, a, 2)
        if single:
            cls, box, dirs = cls[0], box[0], dirs[0]
        return cls, box, dirs


def init_params(key: jax.Array, config: SecondConfig = SMALL):
    """Random initial parameters of :class:`SecondNet`.

    Args:
        key: PRNG key.
        config: detector configuration.

    Returns:
        The parameter pytree (``{"params": ...}``).
    """
    nx, ny, nz = config.grid_shape
    dummy = jnp.zeros((nx, ny, nz * config.num_voxel_features), jnp.float32)
    return SecondNet(config).init(key, dummy)


# -------------------------------------------------------------------- anchors


def anchors(config: SecondConfig) -> jax.Array:
    """(nx, ny, A, 7) anchors x, y, z, l, w, h, θ at the BEV cell centres."""
    nx, ny, _ = config.grid_shape
    vx, vy, _ = config.voxel_size
    xs = config.x_range[0] + (np.arange(nx) + 0.5) * vx
    ys = config.y_range[0] + (np.arange(ny) + 0.5) * vy
    a = len(config.anchor_rotations)
    out = np.zeros((nx, ny, a, 7), np.float32)
    out[..., 0] = xs[:, None, None]
    out[..., 1] = ys[None, :, None]
    out[..., 2] = config.anchor_z
    out[..., 3:6] = np.asarray(config.anchor_size)
    out[..., 6] = np.asarray(config.anchor_rotations)[None, None, :]
    return jnp.asarray(out)


def encode_boxes(gt: jax.Array, anc: jax.Array) -> jax.Array:
    """Residual coding of boxes against anchors (module docstring, item 5).

    Args:
        gt: (..., 7) boxes; anc: (..., 7) anchors.

    Returns:
        (..., 7) residuals.
    """
    da = jnp.sqrt(anc[..., 3] ** 2 + anc[..., 4] ** 2)
    return jnp.stack(
        [
            (gt[..., 0] - anc[..., 0]) / da,
            (gt[..., 1] - anc[..., 1]) / da,
            (gt[..., 2] - anc[..., 2]) / anc[..., 5],
            jnp.log(gt[..., 3] / anc[..., 3]),
            jnp.log(gt[..., 4] / anc[..., 4]),
            jnp.log(gt[..., 5] / anc[..., 5]),
            gt[..., 6] - anc[..., 6],
        ],
        axis=-1,
    )


def decode_boxes(res: jax.Array, anc: jax.Array) -> jax.Array:
    """Inverse of :func:`encode_boxes` ((..., 7) residuals, anchors → boxes).

    Sizes are clipped (log residuals in [−4, 4]) so a bad prediction cannot
    overflow.
    """
    da = jnp.sqrt(anc[..., 3] ** 2 + anc[..., 4] ** 2)
    r = jnp.clip(res, -4.0, 4.0)
    return jnp.stack(
        [
            r[..., 0] * da + anc[..., 0],
            r[..., 1] * da + anc[..., 1],
            r[..., 2] * anc[..., 5] + anc[..., 2],
            jnp.exp(r[..., 3]) * anc[..., 3],
            jnp.exp(r[..., 4]) * anc[..., 4],
            jnp.exp(r[..., 5]) * anc[..., 5],
            res[..., 6] + anc[..., 6],
        ],
        axis=-1,
    )


def limit_period(val: jax.Array, offset: float, period: float) -> jax.Array:
    """Wrap ``val`` into ``[−offset · period, (1 − offset) · period)``."""
    return val - jnp.floor(val / period + offset) * period


def _to_box(b: jax.Array) -> Box:
    return Box(center=b[..., 0:3], size=b[..., 3:6], yaw=b[..., 6])


def _top_anchors(cls: jax.Array, config: SecondConfig) -> jax.Array:
    """(pre_nms,) flat indices of the highest logits of one scan's (nx, ny, A) map (non-finite last)."""
    logits = cls.reshape(-1)
    logits = jnp.where(jnp.isfinite(logits), logits, -jnp.inf)
    return jax.lax.top_k(logits, config.pre_nms)[1]


def _decode_selected(logits: jax.Array, top: jax.Array, res: jax.Array, dir_logits: jax.Array,
                     config: SecondConfig):
    """Decode the K selected anchors.

    Args:
        logits: (K,) class logits of the selected anchors (descending).
        top: (K,) their flat anchor indices.
        res: (K, 7) their box residuals; dir_logits: (K, 2) their direction logits.
        config: detector configuration (static).

    Returns:
        (b (K, 7) boxes x, y, z, l, w, h, θ (a harmless unit box where not finite),
        scores (K,), cand (K,) bool: finite and ``score ≥ score_threshold``).
    """
    logits = jnp.where(jnp.isfinite(logits), logits, -jnp.inf)
    scores = jax.nn.sigmoid(logits)
    anc = anchors(config).reshape(-1, 7)
    dir_label = jnp.argmax(dir_logits, axis=-1)
    b = decode_boxes(res, anc[top])
    rot = limit_period(b[:, 6] - config.dir_offset, 0.0, math.pi)
    yaw = rot + config.dir_offset + math.pi * dir_label.astype(b.dtype)
    yaw = limit_period(yaw, 0.5, 2 * math.pi)
    b = b.at[:, 6].set(yaw)
    finite = jnp.all(jnp.isfinite(b), axis=-1) & jnp.isfinite(scores)
    b = jnp.where(finite[:, None], b, jnp.asarray([1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0], b.dtype)[None, :])
    cand = finite & (scores >= config.score_threshold)
    return b, scores, cand


def nms_suppression_pairs(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The K (K − 1) / 2 ordered pairs (i < j) greedy NMS needs, and where each lies.

    Returns:
        (I (P,), J (P,), table (K, K)): ``table[i, j]`` is the pair index of
        (i, j) for i < j and P (an appended ``False``) elsewhere.
    """
    I, J = np.triu_indices(k, 1)
    table = np.full((k, k), I.size, np.int32)
    table[I, J] = np.arange(I.size, dtype=np.int32)
    return I, J, table


def _nms_select(b: jax.Array, scores: jax.Array, cand: jax.Array, config: SecondConfig) -> Detections:
    """Greedy rotated-BEV NMS over K score-sorted candidates, then the ``max_detections`` best survivors.

    Candidate i (in score order) suppresses a later j when i is still kept
    and ``iou_bev(box_i, box_j) > nms_iou``. Only those K (K − 1) / 2 IoUs
    (i < j) are computed — the lower triangle and the diagonal of the
    pairwise matrix are never read — and the greedy pass is unrolled (K
    static steps on (K,) booleans, one fused kernel instead of a K-step loop).

    Args:
        b: (K, 7) decoded boxes, scores: (K,) descending, cand: (K,) bool.
        config: detector configuration (static).

    Returns:
        :class:`Detections` with M = config.max_detections.
    """
    k = b.shape[0]
    I, J, table = nms_suppression_pairs(k)
    boxes = _to_box(b)
    iou = jax.vmap(metrics.iou_bev)(boxes[I], boxes[J])  # (P,) iou_bev(box_i, box_j), i < j
    over = jnp.concatenate([iou > config.nms_iou, jnp.zeros((1,), bool)])[table]  # (K, K), True only for i < j
    keep = cand
    for i in range(k):  # static: greedy in score order
        keep = keep & ~(keep[i] & over[i])
    ranked = jnp.where(keep, scores, -1.0)
    s_out, idx = jax.lax.top_k(ranked, config.max_detections)
    sel = b[idx]
    valid = s_out >= config.score_threshold
    return Detections(boxes=_to_box(sel), scores=jnp.where(valid, s_out, 0.0), valid=valid)


def decode(cls: jax.Array, box: jax.Array, dirs: jax.Array, config: SecondConfig) -> Detections:
    """Head outputs of one scan → scored, NMS-filtered detections.

    The ``pre_nms`` highest logits are decoded (:func:`_decode_selected`) and
    filtered by greedy rotated NMS (:func:`_nms_select`).

    Args:
        cls: (nx, ny, A) logits; box: (nx, ny, A, 7) residuals; dirs: (nx, ny, A, 2) logits.
        config: detector configuration (static).

    Returns:
        :class:`Detections` with M = config.max_detections.
    """
    top = _top_anchors(cls, config)
    b, scores, cand = _decode_selected(cls.reshape(-1)[top], top, box.reshape(-1, 7)[top],
                                       dirs.reshape(-1, 2)[top], config)
    return _nms_select(b, scores, cand, config)


# ------------------------------------------------------------------ inference


def _check_points(points, valid) -> None:
    if isinstance(points, Tracer):
        return
    shape = np.shape(points)
    if len(shape) != 2 or shape[1] != 4:
        raise ValueError(f"points must have shape (N, 4) (x, y, z, intensity), got {shape}; vmap for batches")
    if valid is not None and not isinstance(valid, Tracer) and np.shape(valid) != shape[:1]:
        raise ValueError(f"valid must have shape ({shape[0]},), got {np.shape(valid)}")


@functools.partial(jax.jit, static_argnames=("config",))
def _detect_jit(params, points, valid, config):
    bev = voxelize(points, valid, config)
    # box / direction heads only at the pre_nms best anchors (what decode reads of the dense maps)
    cls, top, res, dir_logits = SecondNet(config).apply(params, bev, select=lambda c: _top_anchors(c, config))
    b, scores, cand = _decode_selected(cls.reshape(-1)[top], top, res, dir_logits, config)
    return _nms_select(b, scores, cand, config)


def detect(params, points: jax.Array, config: SecondConfig, valid: jax.Array | None = None) -> Detections:
    """Detect cars in one lidar scan (``jax.vmap`` over scans for batches).

    Args:
        params: network parameters (from :func:`load_pretrained`).
        points: (N, 4) x, y, z, intensity in the ego frame (N ≥ 0). Points
            that are NaN / inf or outside the configured range are ignored.
        config: the :class:`SecondConfig` the parameters belong to (static).
        valid: optional (N,) bool mask (e.g. from
            ``lidar_mjx.to_point_cloud``); default: every finite point.

    Returns:
        :class:`Detections` in the ego frame with M = config.max_detections
        (an empty scan gives ``valid`` all false).

    Raises:
        ValueError: on a wrong points / mask shape or a non-SecondConfig config.
    """
    if not isinstance(config, SecondConfig):
        raise ValueError(f"config must be a SecondConfig, got {type(config).__name__}")
    _check_points(points, valid)
    points = jnp.asarray(points, jnp.float32)
    if points.shape[0] == 0:  # static: keep shapes non-empty for top_k / segment_sum
        points = jnp.zeros((1, 4), jnp.float32)
        valid = jnp.zeros((1,), bool)
    if valid is None:
        valid = jnp.ones(points.shape[:1], bool)
    return _detect_jit(params, points, jnp.asarray(valid, bool), config)


@functools.partial(jax.jit, static_argnames=("config", "batch_size"))
def _detect_batch_jit(params, points, valid, config, batch_size):
    fn = lambda pv: _detect_jit.__wrapped__(params, pv[0], pv[1], config)  # noqa: E731
    return jax.lax.map(fn, (points, valid), batch_size=batch_size)


def detect_batch(params, points: jax.Array, config: SecondConfig, valid: jax.Array | None = None,
                 batch_size: int | None = None) -> Detections:
    """:func:`detect` over a batch of scans in one compiled call.

    Same result as ``jax.vmap(detect)``, but computed with :func:`jax.lax.map`
    (``batch_size`` scans at a time, default 1), which on a CPU keeps each
    scan's feature maps in cache and is faster than a wide ``vmap``; on a GPU
    pass a large ``batch_size`` (or use ``vmap``).

    Args:
        params: network parameters.
        points: (B, N, 4) scans; valid: optional (B, N) masks.
        config: the :class:`SecondConfig` (static).
        batch_size: scans per vectorised chunk (static).

    Returns:
        :class:`Detections` with leading (B, M).
    """
    if not isinstance(config, SecondConfig):
        raise ValueError(f"config must be a SecondConfig, got {type(config).__name__}")
    if not isinstance(points, Tracer):
        shape = np.shape(points)
        if len(shape) != 3 or shape[2] != 4:
            raise ValueError(f"points must have shape (B, N, 4), got {shape}")
        if valid is not None and np.shape(valid) != shape[:2]:
            raise ValueError(f"valid must have shape {shape[:2]}, got {np.shape(valid)}")
    points = jnp.asarray(points, jnp.float32)
    if points.shape[1] == 0:
        points = jnp.zeros((points.shape[0], 1, 4), jnp.float32)
        valid = jnp.zeros(points.shape[:2], bool)
    if valid is None:
        valid = jnp.ones(points.shape[:2], bool)
    return _detect_batch_jit(params, points, jnp.asarray(valid, bool), config, batch_size)


# -------------------------------------------------------------------- weights


def save_weights(path_prefix: str, params, config: SecondConfig, record: dict | None = None) -> None:
    """Write ``<prefix>.msgpack`` (flax serialization) and ``<prefix>.json``.

    Args:
        path_prefix: path without extension.
        params: parameters.
        config: their configuration.
        record: extra JSON-serialisable training record.
    """
    os.makedirs(os.path.dirname(os.path.abspath(path_prefix)), exist_ok=True)
    with open(path_prefix + ".msgpack", "wb") as f:
        f.write(serialization.to_bytes(jax.device_get(params)))
    meta = {"model_config": config.to_dict(), "record": record or {}}
    with open(path_prefix + ".json", "w") as f:
        json.dump(meta, f, indent=2, default=float)


def load_weights(path_prefix: str):
    """Read weights written by :func:`save_weights`.

    Returns:
        (SecondConfig, params).

    Raises:
        ValueError: if the files are missing or do not fit the configuration.
    """
    js, mp = path_prefix + ".json", path_prefix + ".msgpack"
    if not (os.path.exists(js) and os.path.exists(mp)):
        raise ValueError(f"no detector weights at {path_prefix}(.json/.msgpack)")
    with open(js) as f:
        meta = json.load(f)
    config = SecondConfig.from_dict(meta["model_config"])
    # shapes only (no forward pass on the host): 0.3 s instead of ~10 s per load
    template = jax.eval_shape(lambda key: init_params(key, config), jax.random.PRNGKey(0))
    with open(mp, "rb") as f:
        params = serialization.from_bytes(template, f.read())
    shapes_ok = jax.tree_util.tree_all(
        jax.tree_util.tree_map(lambda a, b: np.shape(a) == np.shape(b), template, params)
    )
    if not shapes_ok:
        raise ValueError(f"weights at {path_prefix} do not match their configuration")
    return config, jax.tree_util.tree_map(jnp.asarray, params)


@functools.lru_cache(maxsize=2)
def _cached(prefix):
    return load_weights(prefix)


def load_pretrained(name: str = DEFAULT_WEIGHTS):
    """The shipped detector: ``(model_config, params)``.

    Args:
        name: weights file stem in ``croa_jax/weights/`` (default
            ``"second_small"``); its JSON records how it was trained.

    Returns:
        (SecondConfig, params).
    """
    return _cached(os.path.join(WEIGHTS_DIR, name))
