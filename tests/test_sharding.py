"""Sharded evaluation on 8 fake CPU devices equals the 1-device evaluation (issue 7), and so does a
batch of QPs split over 4 of them (``admm_qp.solve_qp_batch(devices=...)``), and so does a per-row map
through ``sharding.split_batch`` / ``pad_batch`` directly.

Runs in a subprocess because the device count is fixed when JAX starts
(``XLA_FLAGS=--xla_force_host_platform_device_count=8``).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import json, sys
import jax, numpy as np
assert len(jax.devices()) == 8, jax.devices()
from croa_jax import evaluation
from croa_jax.lidar_mjx import LidarConfig

cfg = evaluation.EvaluationConfig(time_limit=0.9, lidar=LidarConfig(channels=16, points_per_ring=128),
                                  n_boot=20, n_boot_ap=0)
key = jax.random.PRNGKey(7)
one = evaluation.evaluate(key, ("pf",), 5, cfg, devices=jax.devices()[:1])
eight = evaluation.evaluate(key, ("pf",), 5, cfg, devices=jax.devices())
a, b = one["methods"]["pf"], eight["methods"]["pf"]
report = {"devices_one": one["devices"], "devices_eight": eight["devices"], "chunk_eight": eight["chunk_size"],
          "mismatch": [], "max_float_diff": 0.0, "frames": int(a["frames"]["active"].sum()),
          "detections": int(a["frames"]["det_valid"].sum())}
for part in ("frames", "runs"):
    for k, x in a[part].items():
        y = b[part][k]
        if x.shape != y.shape:
            report["mismatch"].append(f"{k}: shape {x.shape} vs {y.shape}")
        elif np.issubdtype(x.dtype, np.floating):
            d = float(np.nanmax(np.abs(np.where(np.isnan(x) & np.isnan(y), 0.0, x - y)), initial=0.0))
            report["max_float_diff"] = max(report["max_float_diff"], d)
            if not np.allclose(x, y, rtol=1e-5, atol=1e-4, equal_nan=True):
                report["mismatch"].append(f"{k}: max diff {d}")
        elif not np.array_equal(x, y):
            report["mismatch"].append(f"{k}: {int((x != y).sum())} entries differ")
# sharded placement really happened: the scenario batch sits on 8 devices
from croa_jax import scenarios
mesh = evaluation.batch_mesh()
sc = evaluation.shard_batch(scenarios.get_scenario("multilane")(key, 8), mesh)
report["scenario_devices"] = len(sc.ego.sharding.device_set)
# a batch of QPs split over 4 of the devices (5 QPs: padded to 8) equals the unsplit batch, values and gradients
import jax.numpy as jnp
from croa_jax import admm_qp
rng = np.random.default_rng(0)
n, m, B = 6, 9, 5
G = rng.standard_normal((B, n, n))
qp = [jnp.asarray(a, jnp.float32) for a in (G @ G.transpose(0, 2, 1) + np.eye(n), rng.standard_normal((B, n)),
      rng.standard_normal((B, m, n)), -1 - rng.random((B, m)), 1 + rng.random((B, m)))]
s = admm_qp.ADMMSettings(eps_abs=1e-6, eps_rel=1e-6)
f1 = jax.jit(lambda *a: admm_qp.solve_qp_batch(*a, settings=s))
f4 = jax.jit(lambda *a: admm_qp.solve_qp_batch(*a, settings=s, devices=jax.devices()[:4]))
r1, r4 = f1(*qp), f4(*qp)
import chex
chex.assert_shape(r4.x, (B, n))
grad = lambda f: jax.grad(lambda q_: jnp.sum(f(qp[0], q_, *qp[2:]).x ** 2))(qp[1])
report["qp_shape"] = list(r4.x.shape)
report["qp_solved"] = int((r4.status == admm_qp.SOLVED).sum())
report["qp_x_diff"] = float(jnp.abs(r1.x - r4.x).max())
report["qp_grad_diff"] = float(jnp.abs(grad(f1) - grad(f4)).max())
report["qp_grad_norm"] = float(jnp.abs(grad(f1)).max())
report["qp_devices"] = len(f4.lower(*qp).compile().runtime_executable().local_devices())
# sharding.split_batch / pad_batch on their own: a per-row map over 8 devices equals the unsplit map
from croa_jax import sharding
rows = jnp.arange(5 * 3, dtype=jnp.float32).reshape(5, 3)
row_fn = jax.vmap(lambda r: {"sum": jnp.sum(r ** 2), "twice": 2 * r})
padded = sharding.pad_batch(rows, 8)
split = jax.jit(sharding.split_batch(row_fn, jax.devices()))(padded)
chex.assert_shape([split["sum"], split["twice"]], [(8,), (8, 3)])
whole = row_fn(padded)
report["split_diff"] = float(max(jnp.abs(split["sum"] - whole["sum"]).max(), jnp.abs(split["twice"] - whole["twice"]).max()))
report["split_devices"] = len(split["sum"].sharding.device_set)
print("REPORT" + json.dumps(report))
"""


@pytest.mark.timeout(400)
def test_sharded_equals_single_device():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8").strip()
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=380)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [l for l in proc.stdout.splitlines() if l.startswith("REPORT")][-1]
    rep = json.loads(line[len("REPORT"):])
    assert len(rep["devices_one"]) == 1 and len(rep["devices_eight"]) == 8
    assert rep["chunk_eight"] == 8  # 5 runs padded to a multiple of the 8 devices
    assert rep["scenario_devices"] == 8
    assert rep["frames"] > 0
    assert rep["mismatch"] == [], rep
    # admm_qp.solve_qp_batch(devices=...): the split batch is the unsplit one
    assert rep["qp_shape"] == [5, 6] and rep["qp_solved"] == 5 and rep["qp_devices"] == 4
    assert rep["qp_x_diff"] <= 1e-6, rep
    assert rep["split_diff"] == 0.0 and rep["split_devices"] == 8, rep
    assert rep["qp_grad_norm"] > 1e-3 and rep["qp_grad_diff"] <= 1e-5 * max(1.0, rep["qp_grad_norm"]), rep


def test_pad_batch_and_single_device_split():
    """sharding.pad_batch repeats the last row (against numpy), rejects a batch larger than the size and an
    empty one;
    split_batch over one device is the function itself; batch_mesh needs a device."""
    import chex
    import jax
    import jax.numpy as jnp
    import numpy as np

    from croa_jax import sharding

    tree = {"a": np.arange(6.0).reshape(3, 2), "b": np.array([1, 2, 3])}
    out = jax.jit(lambda t: sharding.pad_batch(t, 5))(tree)
    chex.assert_shape([out["a"], out["b"]], [(5, 2), (5,)])
    np.testing.assert_array_equal(out["a"], np.concatenate([tree["a"], np.repeat(tree["a"][-1:], 2, axis=0)]))
    np.testing.assert_array_equal(out["b"], [1, 2, 3, 3, 3])
    with pytest.raises(ValueError, match="larger"):
        sharding.pad_batch(tree, 2)
    with pytest.raises(ValueError, match="empty batch"):
        sharding.pad_batch(np.zeros((0, 2)), 4)
    fn = jax.vmap(jnp.sin)
    assert sharding.split_batch(fn, jax.devices()[:1]) is fn
    with pytest.raises(ValueError, match="at least one device"):
        sharding.batch_mesh([])
