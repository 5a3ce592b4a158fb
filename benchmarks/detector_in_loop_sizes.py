"""How well a detector sizes the evaluation's cars along the road (README, "The shipped detector").

Run: ``python benchmarks/detector_in_loop_sizes.py [--weights PREFIX] [--points-per-ring 1024]
[--scenarios 16] [--positions 9]``.

For ``--scenarios`` jittered multilane scenarios (seed 0) the ego stands at
``--positions`` points x = 0 … 40 m along its lane (its start y, heading 0).
Each pose gets one lidar scan ("boxes" backend, the evaluation's lidar with
the given azimuth resolution) and one detection. For every true car the
detection of highest BEV IoU is taken. Printed as one JSON line: per class
(target, obstacles) the share of frames with IoU > 0.3 and > 0.7, the mean
predicted length and width of the matched (IoU > 0.3) detections against the
true ones, and their mean centre error. For the target on its *detectable*
frames (≥ 10 lidar points, the evaluation's rule) the median IoU and the
shares above 0.5 and 0.7. It is a diagnostic, not a timed benchmark.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np

from croa_jax import evaluation, lidar_mjx, metrics, perception, scenarios, second


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", default=None, help="weights prefix (default: the shipped detector)")
    ap.add_argument("--points-per-ring", type=int, default=1024)
    ap.add_argument("--scenarios", type=int, default=16)
    ap.add_argument("--positions", type=int, default=9)
    args = ap.parse_args(argv)
    mcfg, params = second.load_weights(args.weights) if args.weights else second.load_pretrained()
    lidar = dataclasses.replace(evaluation._default_lidar(), points_per_ring=args.points_per_ring)
    batch = scenarios.get_scenario("multilane")(jax.random.PRNGKey(0), args.scenarios)
    scene = lidar_mjx.build_scene(jax.tree_util.tree_map(lambda a: a[0], batch))

    @jax.jit
    def frame(sc, pose, key):
        scan = lidar_mjx.scan(scene, sc, pose, lidar, key)
        pts, valid = lidar_mjx.to_point_cloud(scan)
        det = second.detect(params, pts, mcfg, valid=valid)
        gt = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]),
                                    perception.boxes_to_ego(jax.tree_util.tree_map(lambda a: a[None], sc.target), pose),
                                    perception.boxes_to_ego(sc.obstacles, pose))
        iou, _ = metrics.pairwise_iou_bev_3d(det.boxes, gt)
        iou = jnp.where(det.valid[:, None], iou, 0.0)
        best = jnp.argmax(iou, axis=0)
        return (lidar_mjx.target_point_count(scene, scan), iou.max(0), det.boxes.size[best],
                det.boxes.center[best, :2] - gt.center[:, :2], gt.size)

    out = []
    for b in range(args.scenarios):
        sc = jax.tree_util.tree_map(lambda a: a[b], batch)
        for x in np.linspace(0.0, 40.0, args.positions):
            pose = jnp.asarray([x, float(sc.ego[1]), 0.0], jnp.float32)
            out.append(jax.device_get(frame(sc, pose, jax.random.PRNGKey(b))))
    n_t, iou, size, dc, gsize = (np.stack(a) for a in zip(*out))
    res = {"frames": len(out), "points_per_ring": args.points_per_ring, "weights": args.weights or "shipped"}
    for name, j in (("target", np.s_[:, :1]), ("obstacles", np.s_[:, 1:])):
        i, m = iou[j], iou[j] > 0.3
        res[name] = {"iou_gt_0.3": float(m.mean()), "iou_gt_0.7": float((i > 0.7).mean()),
                     "pred_length": float(size[j][..., 0][m].mean()), "true_length": float(gsize[j][..., 0].mean()),
                     "pred_width": float(size[j][..., 1][m].mean()), "true_width": float(gsize[j][..., 1].mean()),
                     "centre_error": float(np.linalg.norm(dc[j], axis=-1)[m].mean())}
    det = iou[n_t >= 10, 0]
    res["target_detectable"] = {"frames": int(det.size), "median_iou": float(np.median(det)),
                                "iou_gt_0.5": float((det > 0.5).mean()), "iou_gt_0.7": float((det > 0.7).mean())}
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
