"""Detector speed (issue 6): inference per scan and training throughput.

Run: ``python benchmarks/bench_detector.py [--quick] [--batch 8] [--train-batch 0]
[--model small|large] [--random-weights]``.

Prints one JSON line per measurement:
``{name, machine, value, unit, reference, reference_value, ratio, goal, met}``
(``reference`` is the issue's goal, ``ratio`` = goal / value for times and
value / goal for rates, so ratio ≥ 1 means the goal is met).

Measurements (input: one default lidar scan, 64 × 2,048 = 131,072 points
with a validity mask, of a random training layout):

* ``detector_single_ms/<model>``: one jitted :func:`croa_jax.second.detect`
  call (voxelisation, network, decoding, NMS); goal ≤ 50 ms on the 2-core
  CPU for the small configuration.
* ``detector_batched_ms_per_scan/<model>/B=<B>``: a jitted ``vmap`` of detect
  over B scans, per scan; the evaluation's CPU goal is ≤ 20 ms per scan.
* ``detector_detect_batch_ms_per_scan/<model>/B=<B>`` (CPU only):
  :func:`croa_jax.second.detect_batch` (``lax.map`` over the scans, one
  compiled call), per scan; same goal.
* ``detector_batched_scans_per_s/<model>/B=<B>``: the same as a rate; goal on
  an H100 ≥ 1,000 scans/s (use ``--batch 256``).
* ``detector_train_samples_per_s/<model>/B=<B>`` (with ``--train-batch B``):
  training step throughput including the on-the-fly scan generation and
  target assignment; goal on an H100 ≥ 1,000 samples/s.

Timing: the minimum over ``--repeats`` calls after a warm-up (compile) call,
with ``block_until_ready``.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

from benchmarks import common  # noqa: E402
from croa_jax import detector_data, lidar_mjx, second  # noqa: E402
from croa_jax import train_detector as T  # noqa: E402


def _emit(name, value, unit, reference=None, reference_value=None, goal=None, met=None):
    """One JSON line in the runner's format (``benchmarks.common``)."""
    common.emit(common.make_entry(name, value, unit, reference, reference_value, goal, met))


def _timed(fn, *args, repeats: int) -> float:
    """Seconds per call: the minimum over ``repeats`` calls after one warm-up."""
    return common.time_call(fn, *args, repeats=repeats, fresh_compile=False).min_s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer repeats")
    p.add_argument("--model", default="small", choices=["small", "large"])
    p.add_argument("--batch", type=int, nargs="+", default=[8])
    p.add_argument("--train-batch", type=int, default=0, help="also time training steps at this batch (0: skip)")
    p.add_argument("--random-weights", action="store_true", help="do not load the shipped weights")
    p.add_argument("--repeats", type=int, default=10)
    args = p.parse_args(argv)
    repeats = 3 if args.quick else args.repeats
    on_cpu = jax.devices()[0].platform == "cpu"
    if args.model == "small" and not args.random_weights:
        cfg, params = second.load_pretrained()
    else:
        cfg = second.SMALL if args.model == "small" else second.LARGE
        params = second.init_params(jax.random.PRNGKey(0), cfg)
    lidar = lidar_mjx.LidarConfig()
    sample = jax.jit(lambda k: detector_data.make_sample(k, lidar, cfg))
    pts, valid = sample(jax.random.PRNGKey(3))[:2]

    t = _timed(lambda p, v: second.detect(params, p, cfg, v), pts, valid, repeats=repeats)
    goal = 50.0 if on_cpu else None
    _emit(f"detector_single_ms/{args.model}", 1e3 * t, "ms", "issue 6 goal (2-core CPU)" if on_cpu else None,
         goal, "≤ 50 ms per scan on the 2-core CPU (small)", (1e3 * t <= 50.0) if on_cpu else None)

    batched = jax.jit(jax.vmap(lambda p, v: second._detect_jit.__wrapped__(params, p, v, cfg)))
    for b in args.batch:
        keys = jax.random.split(jax.random.PRNGKey(4), b)
        pb, vb = jax.jit(jax.vmap(sample))(keys)[:2]
        t = _timed(batched, pb, vb, repeats=repeats)
        ms = 1e3 * t / b
        _emit(f"detector_batched_ms_per_scan/{args.model}/B={b}", ms, "ms",
             "evaluation budget (2-core CPU)" if on_cpu else None, 20.0 if on_cpu else None,
             "≤ 20 ms per scan batched on the 2-core CPU", (ms <= 20.0) if on_cpu else None)
        if on_cpu:
            t_map = _timed(lambda p, v: second.detect_batch(params, p, cfg, v), pb, vb, repeats=repeats)
            ms_map = 1e3 * t_map / b
            _emit(f"detector_detect_batch_ms_per_scan/{args.model}/B={b}", ms_map, "ms",
                 "evaluation budget (2-core CPU)", 20.0, "≤ 20 ms per scan batched on the 2-core CPU (lax.map)",
                 ms_map <= 20.0)
        rate = b / t
        _emit(f"detector_batched_scans_per_s/{args.model}/B={b}", rate, "scans/s",
             None if on_cpu else "issue 6 goal (H100)", None if on_cpu else 1000.0,
             "≥ 1000 scans/s on an H100", None if on_cpu else rate >= 1000.0)

    if args.train_batch > 0:
        tc = T.TrainConfig(model=args.model, num_train=args.train_batch, num_val=0, epochs=1,
                           batch_size=args.train_batch)
        opt, step = T.make_train_step(tc)
        p0 = second.init_params(jax.random.PRNGKey(0), tc.model_config)
        st = opt.init(p0)
        keys = T.split_keys(tc)[0]
        t = _timed(lambda p, s, k: step(p, s, k)[2], p0, st, keys, repeats=max(repeats // 2, 2))
        rate = args.train_batch / t
        _emit(f"detector_train_samples_per_s/{args.model}/B={args.train_batch}", rate, "samples/s",
             None if on_cpu else "issue 6 goal (H100)", None if on_cpu else 1000.0,
             "≥ 1000 training samples/s on an H100 (scan generation included)",
             None if on_cpu else rate >= 1000.0)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
