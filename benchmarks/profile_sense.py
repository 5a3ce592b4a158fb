"""Split of the evaluation's batched sensing tick into its parts (issue 7: "make the sensing tick cheaper").

Run: ``python benchmarks/profile_sense.py [--batch 16] [--repeats 5] [--strategy vmap|map|chunks]
[--chunks 4] [--active-fraction 1.0] [--points-per-ring 1024] [--parts lidar,detector,...]``
(on the GPU: ``--batch 1000``, the 4 × 1,000-run evaluation's batch).

Each part of :func:`croa_jax.evaluation._make_loop_functions`' ``sense`` step
is jitted on its own, batched over ``B`` runs of the multilane scenario with
``jax.vmap`` (the accelerator form), and measured three ways:

* ``ms``: the median of ``--repeats`` blocked calls after a warm-up;
* ``compile_s``: trace + lower + compile of that part alone;
* ``gflop`` / ``mbytes``: XLA's ``cost_analysis()`` of the compiled part
  (FLOPs and bytes accessed; on a GPU the proportions follow these more than
  the CPU times do);
* ``kernels`` / ``loops``: fusions + convolutions + custom calls and
  ``while`` loops in the optimised HLO (on a GPU, each kernel is compiled
  and launched, and each loop step costs a launch round: proxies of compile
  time and of latency).

Parts: ``lidar`` (:func:`croa_jax.lidar_mjx.scan`, "boxes"), ``target_counts``
(ground-truth target points and the target-alone second ray pass),
``point_cloud``, the detector split into ``voxelize``, ``network``
(:class:`croa_jax.second.SecondNet`: middle layer, backbone convolutions and
heads), ``decode`` (box decoding of the top-k anchors), ``nms`` (pairwise
rotated IoU + greedy pass + final top-k; trees before the cheaper detector
report ``decode+nms`` instead, from the dense head maps) and ``detector``
(all of it, :func:`croa_jax.second.detect`), ``top_k`` (the ``pre_nms``
anchor selection alone) beside ``top_k_2stage`` (an exact two-stage
alternative, only here: worth it where the full-row top-k is a sort, as on
XLA:GPU for k > 16), ``frame_metrics`` (KITTI levels
and the BEV / 3D greedy matches), ``perception`` (free-space rays, screening,
target track, obstacle memory) and ``sense`` (the whole compiled step as the
evaluation runs it, with ``--strategy`` and ``--active-fraction`` of the runs
not yet ended). Prints one JSON line per part and figure in the benchmark
format (``benchmarks.common``) and a table.

Caveat: XLA's cost analysis counts a loop body once, so parts with loops
(``lax.map`` / ``lax.scan``: the lidar's ring loop on a CPU, the clipping's
4-step scan in ``nms`` / ``frame_metrics``, the matching and memory scans,
"map" / "chunks" ``sense``) are under-counted by their trip counts.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import common  # noqa: E402


def _cost(compiled) -> tuple[float, float]:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    ca = ca or {}
    return float(ca.get("flops", float("nan"))), float(ca.get("bytes accessed", float("nan")))


def measure(name: str, fn, args, repeats: int) -> dict:
    """Compile ``jax.jit(fn)`` on ``args`` and time it; returns {ms, compile_s, gflop, mbytes}."""
    jf = jax.jit(fn)
    t0 = time.perf_counter()
    compiled = jf.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    flops, nbytes = _cost(compiled)
    hlo = compiled.as_text()
    kernels = hlo.count(" fusion(") + hlo.count(" convolution(") + hlo.count(" custom-call(")
    loops = hlo.count(" while(")
    out = jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return {"part": name, "ms": 1e3 * statistics.median(times), "compile_s": compile_s, "gflop": flops / 1e9,
            "mbytes": nbytes / 1e6, "kernels": kernels, "loops": loops, "out": out}


def top_k_two_stage(cls, k: int, rows: int = 160):
    """Indices of the k best logits of one (nx, ny, A) map as ``second._top_anchors`` (ties included):
    the k best of each of ``rows`` equal slices, then the k best of those (profile-only alternative)."""
    logits = cls.reshape(-1)
    logits = jnp.where(jnp.isfinite(logits), logits, -jnp.inf)
    n = logits.shape[0]
    v, i = jax.lax.top_k(logits.reshape(rows, n // rows), k)
    i = i + (jnp.arange(rows) * (n // rows))[:, None]
    return i.reshape(-1)[jax.lax.top_k(v.reshape(-1), k)[1]]


def build(batch: int, points_per_ring: int, strategy: str, chunks: int = 4):
    """The evaluation's loop functions, a batch of scenarios and carries, and the detector."""
    from croa_jax import evaluation, scenarios
    from croa_jax.lidar_mjx import LidarConfig, build_scene

    extra = {"chunks": chunks} if strategy == "chunks" else {}  # (earlier versions have no "chunks")
    cfg = evaluation.EvaluationConfig(lidar=LidarConfig(points_per_ring=points_per_ring), strategy=strategy,
                                      **extra)
    det = evaluation.load_detector()
    k_scen, k_runs = jax.random.split(jax.random.PRNGKey(0))
    scenario = scenarios.get_scenario(cfg.scenario)(k_scen, batch)
    scene = build_scene(scenario[0], cfg.planner.vehicle)
    init, sense, act = evaluation._make_loop_functions(cfg, scene, det)
    carry = jax.jit(init)(scenario, jax.random.split(k_runs, batch))
    return cfg, det, scene, scenario, carry, sense


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--strategy", default="vmap", choices=["vmap", "map", "chunks"])
    p.add_argument("--chunks", type=int, default=4, help="chunks of --strategy chunks")
    p.add_argument("--active-fraction", type=float, default=1.0,
                   help="fraction of the B runs still active in the 'sense' part (the others ended; "
                        "a random subset): what 'map' / 'chunks' skip and 'vmap' computes anyway")
    p.add_argument("--points-per-ring", type=int, default=1024)
    p.add_argument("--parts", default="all")
    args = p.parse_args(argv)
    from croa_jax import evaluation, geometry, lidar_mjx, metrics, perception, second

    cfg, det, scene, scenario, carry, sense = build(args.batch, args.points_per_ring, args.strategy, args.chunks)
    n_active = int(round(args.active_fraction * args.batch))
    ended = np.random.default_rng(0).permutation(args.batch) >= n_active
    carry_sense = carry.replace(done=jnp.asarray(ended))
    from croa_jax.second import load_pretrained

    mcfg, params = load_pretrained()
    want = None if args.parts == "all" else set(args.parts.split(","))
    machine = common.machine_label()
    results = {}

    def run(name, fn, *a):
        if want is not None and name not in want:  # not measured: only its output for the next parts
            return jax.jit(fn)(*a)
        r = measure(name, fn, a, args.repeats)
        results[name] = r
        for key, unit in (("ms", "ms"), ("compile_s", "s"), ("gflop", "GFLOP"), ("mbytes", "MB"),
                          ("kernels", "kernels"), ("loops", "while loops")):
            tag = f"/{args.strategy}/active={args.active_fraction:g}" if name == "sense" else ""
            common.emit(common.make_entry(f"sense_part_{key}/{name}/B={args.batch}{tag}", r[key], unit))
        return r["out"]

    V = jax.vmap
    lcfg = cfg.lidar

    def lidar(c, sc):
        return V(lambda c1, s1: lidar_mjx.scan(scene, s1, c1.pose, lcfg, jax.random.fold_in(c1.key, c1.tick),
                                               backend="boxes"))(c, sc)

    scans = run("lidar", lidar, carry, scenario)
    run("target_counts", V(lambda sc, s: (lidar_mjx.target_point_count(scene, s),
                                         evaluation._target_alone_points(scene, sc, s, lcfg))), scenario, scans)
    pts, pvalid = run("point_cloud", V(lidar_mjx.to_point_cloud), scans)
    pts = pts.astype(jnp.float32)
    bev = run("voxelize", V(lambda a, b: second.voxelize(a, b, mcfg)), pts, pvalid)
    if hasattr(second, "_top_anchors"):  # the network with the box / direction heads at the top anchors only
        def net(pr, x):
            return V(lambda x1: second.SecondNet(mcfg).apply(pr, x1,
                                                             select=lambda c: second._top_anchors(c, mcfg)))(x)

        heads = run("network", net, params, bev)

        def decode(cl, top, res, dl):
            return second._decode_selected(cl.reshape(-1)[top], top, res, dl, mcfg)

        cand = run("decode", V(decode), *heads)
        run("nms", V(lambda *x: second._nms_select(*x, mcfg)), *cand)
    else:  # the dense heads and decode of earlier versions
        heads = run("network", lambda pr, x: second.SecondNet(mcfg).apply(pr, x), params, bev)
        run("decode+nms", V(lambda c, b, d: second.decode(c, b, d, mcfg)), *heads)
    if hasattr(second, "_top_anchors"):
        # the pre_nms selection alone, and an exact two-stage alternative (XLA:GPU's TopK kernel takes
        # k <= 16 only; a larger k is a sort of the whole 25,600-logit row): is it worth it on the GPU?
        run("top_k", V(lambda c: second._top_anchors(c, mcfg)), heads[0])
        run("top_k_2stage", V(lambda c: top_k_two_stage(c, mcfg.pre_nms)), heads[0])
    dets = run("detector", V(lambda a, b: det.fn(params, a, b)), pts, pvalid)

    camera = metrics.VirtualCamera(position=(0.0, 0.0, float(lcfg.mount_height)))

    def frame_metrics(c, sc, d):
        d_boxes, d_scores, d_valid = d
        pose = c.pose
        tgt_ego = perception.boxes_to_ego(jax.tree_util.tree_map(lambda a: a[None], sc.target), pose)
        obs_ego = perception.boxes_to_ego(sc.obstacles, pose)
        t_level = metrics.box_levels(tgt_ego, jnp.ones((1,), pose.dtype), camera)[0]
        d_level = metrics.box_levels(d_boxes, jnp.ones(d_scores.shape, pose.dtype), camera)
        gt_all = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), tgt_ego, obs_ego)
        gt_valid = jnp.ones(gt_all.yaw.shape, bool)
        if hasattr(metrics, "pairwise_iou_bev_3d"):  # one clipping for both IoUs (as the evaluation does)
            iou_bev, iou_3d = metrics.pairwise_iou_bev_3d(d_boxes, gt_all)
            m_bev, _ = metrics.match_iou(iou_bev, d_scores, d_valid, gt_valid, cfg.iou_threshold)
            m_3d, _ = metrics.match_iou(iou_3d, d_scores, d_valid, gt_valid, cfg.iou_threshold)
        else:
            m_bev, _ = metrics.match_frame(d_boxes, d_scores, d_valid, gt_all, gt_valid, cfg.iou_threshold, "bev")
            m_3d, _ = metrics.match_frame(d_boxes, d_scores, d_valid, gt_all, gt_valid, cfg.iou_threshold, "3d")
        return t_level, d_level, m_bev, m_3d

    run("frame_metrics", V(frame_metrics), carry, scenario, dets)
    tcfg, veh = cfg.tracker, cfg.planner.vehicle

    def free_rays(a, b):
        return evaluation._free_space_rays(a, b, lcfg, tcfg.free_ray_stride)


    def screen(c, d, fp, fv):
        d_boxes, d_scores, d_valid = d
        pose = c.pose
        world = perception.boxes_to_world(d_boxes, pose)
        ego_now = geometry.ego_box(pose, veh)
        sensor = jnp.asarray([0.0, 0.0, lcfg.mount_height], pose.dtype)
        n_cand = min(tcfg.max_candidates, d_scores.shape[0])
        cand = jax.tree_util.tree_map(lambda a: a[:n_cand], d_boxes)
        seen = perception.contradicted(cand, sensor, fp, fv, tcfg)
        seen = jnp.concatenate([seen, jnp.ones((d_scores.shape[0] - n_cand,), bool)])
        return (d_valid & (d_scores >= tcfg.score_threshold) & ~perception.centred_on_ego(world, ego_now)
                & ~perception.behind_ego(world, ego_now, tcfg.behind_margin)
                & perception.plausible_size(d_boxes, tcfg) & ~seen), world

    def memory(c, d, usable, world, fp, fv):
        d_boxes, d_scores, d_valid = d
        pose = c.pose
        ego_now = geometry.ego_box(pose, veh)
        sensor = jnp.asarray([0.0, 0.0, lcfg.mount_height], pose.dtype)
        track = perception.predict_track(c.track, 0.1, tcfg)
        track, t_index = perception.update_track(track, world.center[:, :2], usable, tcfg, d_scores)
        not_target = jnp.arange(d_scores.shape[0]) != t_index
        mem, _ = perception.carve_memory(c.memory, pose, sensor, fp, fv, tcfg)
        mem = perception.update_memory(mem, world, usable & not_target, d_scores, 0.0, tcfg)
        mem, _ = perception.free_duplicate_slots(mem, tcfg)
        mem = perception.forget_under_ego(mem, ego_now)
        mem = perception.forget_behind_ego(mem, ego_now, tcfg.behind_margin)
        return perception.planner_obstacles(mem, pose, tcfg), track

    free = run("free_rays", free_rays, pts, pvalid)
    usable, world = run("screening", V(screen), carry, dets, *free)
    run("track+memory", V(memory), carry, dets, usable, world, *free)
    run("sense", lambda c, sc, pr: sense(c, sc, pr), carry_sense, scenario, params)
    total = sum(r["ms"] for k, r in results.items() if k not in ("sense", "detector"))
    print(f"# sum of the parts (without 'sense', 'detector'): {total:.1f} ms; machine {machine}", flush=True)
    print("# part            ms    compile_s    GFLOP      MB  kernels  loops", flush=True)
    for k, r in results.items():
        print(f"# {k:14s} {r['ms']:8.2f} {r['compile_s']:9.2f} {r['gflop']:9.3f} {r['mbytes']:9.1f} "
              f"{r['kernels']:8d} {r['loops']:6d}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
