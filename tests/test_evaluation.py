"""Tests for croa_jax.evaluation: metrics aggregation, AP on detectable frames, CLI, closed loop (issue 7)."""

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from croa_jax import evaluation, metrics
from croa_jax.planner import PlannerConfig
from croa_jax.types import Box

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- statistics


def test_run_stats_match_direct_numpy():
    rng = np.random.default_rng(0)
    B, T = 7, 40
    lengths = rng.integers(5, T, size=B)
    active = np.arange(T)[None, :] < lengths[:, None]
    pts = rng.integers(0, 60, size=(B, T)) * (rng.uniform(size=(B, T)) < 0.6)
    reached = rng.uniform(size=B) < 0.7
    ttt = lengths * 0.1
    coll = np.zeros((B, T), bool)
    coll[2, 3] = True
    coll[4, T - 1] = True  # inactive frame: must not count
    st = evaluation.RunStats(active, pts, reached, ttt, coll)
    est = st.statistics(np.ones(B))
    a = pts[active]
    assert est["frames"] == active.sum()
    assert est["detectable_frames"] == (a >= 10).sum()
    np.testing.assert_allclose(est["occlusion_ratio"], np.mean(a < 10))
    np.testing.assert_allclose(est["target_points_mean"], a.mean())
    assert est["target_points_median"] == np.quantile(a, 0.5, method="inverted_cdf")
    assert est["target_points_top15"] == np.quantile(a, 0.85, method="inverted_cdf")
    np.testing.assert_allclose(est["time_to_target_mean"], ttt[reached].mean())
    assert est["stuck_runs"] == (~reached).sum()
    assert est["collisions"] == (coll & active).any(1).sum()
    assert est["collision_frames"] == (coll & active).sum()
    # bootstrap: rows are resamples of the runs; one resample equals the direct computation on it
    W = evaluation.bootstrap_weights(B, 50, seed=1)
    chex.assert_shape(W, (50, B))
    np.testing.assert_allclose(W.sum(1), B)
    idx = np.repeat(np.arange(B), W[3].astype(int))
    boot = st.statistics(W)
    a3 = np.concatenate([pts[i][active[i]] for i in idx])
    np.testing.assert_allclose(boot["occlusion_ratio"][3], np.mean(a3 < 10))
    assert boot["target_points_median"][3] == np.quantile(a3, 0.5, method="inverted_cdf")
    s = evaluation.summarize_runs(st, W)
    lo, hi = s["ci95"]["occlusion_ratio"]
    assert lo <= hi and isinstance(s["detectable_frames"], int)


def test_identical_runs_give_degenerate_ci_and_paired_difference():
    B, T = 5, 10
    active = np.ones((B, T), bool)
    pts_a = np.tile(np.arange(T) * 3, (B, 1))
    pts_b = np.tile(np.arange(T), (B, 1))
    reached = np.ones(B, bool)
    st_a = evaluation.RunStats(active, pts_a, reached, np.full(B, 5.0), np.zeros((B, T), bool))
    st_b = evaluation.RunStats(active, pts_b, reached, np.full(B, 6.0), np.zeros((B, T), bool))
    W = evaluation.bootstrap_weights(B, 200, seed=0)
    s = evaluation.summarize_runs(st_a, W)
    assert s["ci95"]["occlusion_ratio"][0] == pytest.approx(s["occlusion_ratio"])
    assert s["ci95"]["occlusion_ratio"][1] == pytest.approx(s["occlusion_ratio"])
    d = evaluation.paired_differences(st_b, st_a, W)
    assert d["occlusion_ratio"]["difference"] == pytest.approx(np.mean(pts_b < 10) - np.mean(pts_a < 10))
    assert d["occlusion_ratio"]["excludes_zero"]
    assert d["time_to_target_mean"]["difference"] == pytest.approx(1.0)


def test_markdown_table1_holds_the_printed_table_cells():
    """``table1.md``: the text table's cells (ours with CIs, the paper's beside) as Markdown rows, then
    the paired differences, safety counts and unreached causes as a list."""
    def method(frames, occ, ap, stuck):
        return {"detectable_frames": frames, "occlusion_ratio": occ, "ap_r40_moderate": ap, "ap_r40_hard": None,
                "collisions": 0, "stuck_runs": stuck, "time_to_target": {"mean": 9.66},
                "ci95": {"detectable_frames": [462, 732], "occlusion_ratio": [0.64, 0.773],
                         "ap_r40_moderate": [50.9, 74.4], "time_to_target_mean": [9.3, 10.0]},
                "safety_stops": 3, "guard_stops": 0,
                "unreached_causes": {c: (1 if c == "planner_stop" else 0) for c in evaluation.UNREACHED_CAUSES}}
    summary = {"methods": {"croa": method(599, 0.706, 63.8, 1), "pf": method(0, 1.0, None, 20)},
               "comparisons": {"pf_minus_croa": {"occlusion_ratio": {"difference": 0.294, "ci95": [0.227, 0.36]},
                                                 "detectable_frames": {"difference": -599.0, "ci95": [-732, -462]}}}}
    md = evaluation.format_table_markdown(summary, 20, "detector")
    text = evaluation.format_table(summary, 20, "detector")
    lines = md.splitlines()
    assert lines[0].startswith("**Table 1 — ours: 20 runs, detector perception") and lines[1] == ""
    assert lines[2].startswith("| method | detectable frames | (paper) |") and set(lines[3]) <= set("|- ")
    croa = [c.strip() for c in lines[4].strip("|").split("|")]
    assert croa == ["CROA", "599 [462, 732]", "764", "70.6% [64.0, 77.3]%", "46.7%", "63.8% [50.9, 74.4]%", "82.5%",
                    "—", "75.0%", "0", "1", "9.7 [9.3, 10.0]"]
    text_croa = [c.strip() for c in text.splitlines()[3].split(" | ")]
    assert croa == text_croa  # the same cells as the printed table
    assert lines[5].startswith("| PF | 0 [462, 732] | 45 |")
    assert "- pf_minus_croa: occlusion ratio +29.4 pp [22.7, 36.0]; detectable frames -599 [-732, -462]" in lines
    assert lines[-1].startswith("Runs that did not reach the target, by cause: CROA 1 (planner stop 1)")
    assert lines[-2] == "" and lines[-4] == ""  # separate paragraphs, not lazy continuations of the list
    assert md.endswith("\n") and md.count("\n|") == 4


# ----------------------------------------------------------------------------- AP on detectable frames


def _synthetic_frames(rng, B, T, D, K):
    """Random ego-frame ground truth (target + K obstacles) and noisy detections, NumPy records."""
    gt_c = np.zeros((B, T, 1 + K, 3))
    gt_c[..., 0] = rng.uniform(8, 30, size=(B, T, 1 + K))
    gt_c[..., 1] = rng.uniform(-8, 8, size=(B, T, 1 + K))
    gt_c[..., 1] += np.arange(1 + K) * 17.0  # far apart: cars never overlap
    gt_c[..., 2] = 0.8
    gt_s = np.broadcast_to(np.array([4.0, 1.8, 1.6]), (B, T, 1 + K, 3)).copy()
    gt_y = rng.uniform(-0.3, 0.3, size=(B, T, 1 + K))
    src = rng.integers(-1, 1 + K, size=(B, T, D))  # which car a detection is near (-1: nowhere)
    srcc = np.clip(src, 0, None)
    take = lambda a: np.take_along_axis(a, srcc.reshape(B, T, D, *([1] * (a.ndim - 3))), axis=2)  # noqa: E731
    det_c = take(gt_c) + rng.normal(0, 0.25, size=(B, T, D, 3)) * np.array([1, 1, 0.2])
    det_c[src < 0] = np.array([60.0, -10.0, 0.8]) + rng.normal(0, 3, size=((src < 0).sum(), 3))
    det_s = take(gt_s) * rng.uniform(0.9, 1.1, size=(B, T, D, 3))
    det_y = take(gt_y[..., None])[..., 0] + rng.normal(0, 0.05, size=(B, T, D))
    scores = rng.uniform(0.05, 1.0, size=(B, T, D))
    valid = rng.uniform(size=(B, T, D)) < 0.85
    t_level = rng.integers(0, 4, size=(B, T))
    d_level = rng.integers(0, 4, size=(B, T, D))
    return gt_c, gt_s, gt_y, det_c, det_s, det_y, scores, valid, t_level, d_level


def test_ap_on_detectable_frames_equals_metrics_ap_r40():
    rng = np.random.default_rng(3)
    B, T, D, K = 4, 6, 5, 2
    gt_c, gt_s, gt_y, det_c, det_s, det_y, scores, valid, t_level, d_level = _synthetic_frames(rng, B, T, D, K)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    match = jax.jit(jax.vmap(jax.vmap(lambda dc, ds, dy, sc, v, gc, gs, gy: metrics.match_frame(
        Box(dc, ds, dy), sc, v, Box(gc, gs, gy), jnp.ones(gy.shape, bool), 0.7, "bev")[0])))
    m = np.asarray(match(f32(det_c), f32(det_s), f32(det_y), f32(scores), jnp.asarray(valid), f32(gt_c), f32(gt_s),
                         f32(gt_y)))
    chex.assert_shape(m, (B, T, D))
    detectable = rng.uniform(size=(B, T)) < 0.6
    # non-detectable frames get confident false positives: they must not change the AP
    far = ~detectable
    scores_mod = scores.copy()
    scores_mod[far] = 0.99
    m_mod = m.copy()
    m_mod[far] = -1
    valid_mod = valid.copy()
    valid_mod[far] = True
    rec = {"det_match_bev": m_mod, "det_valid": valid_mod, "det_level": d_level, "target_level": t_level,
           "det_scores": scores_mod}
    for diff, name in ((1, "moderate"), (2, "hard")):
        ap, ci, n_gt = evaluation.ap_with_ci(rec, detectable, diff, "bev", np.zeros((0, B)))
        det_frames, gt_frames = [], []
        for b in range(B):
            for t in range(T):
                if not detectable[b, t]:
                    continue
                det_frames.append({"boxes": Box(det_c[b, t], det_s[b, t], det_y[b, t]), "scores": scores[b, t],
                                   "valid": valid[b, t], "levels": d_level[b, t]})
                gt_frames.append({"boxes": Box(gt_c[b, t], gt_s[b, t], gt_y[b, t]),
                                  "levels": np.array([t_level[b, t]] + [3] * K)})
        ref = metrics.ap_r40(det_frames, gt_frames, difficulty=name, iou_threshold=0.7, mode="bev")
        assert n_gt == int((t_level[detectable] <= diff).sum())
        assert ap == pytest.approx(ref, abs=1e-9), name
        assert ap > 0
        # with every frame scored, the planted false positives lower the AP
        ap_all, _, _ = evaluation.ap_with_ci(rec, np.ones((B, T), bool), diff, "bev", np.zeros((0, B)))
        assert ap_all < ap
    # bootstrap CI brackets are ordered and contain values in [0, 100]
    W = evaluation.bootstrap_weights(B, 30, seed=0)
    ap, ci, _ = evaluation.ap_with_ci(rec, detectable, 2, "bev", W)
    assert 0 <= ci[0] <= ci[1] <= 100


def test_weighted_bootstrap_ap_equals_concatenating_the_drawn_runs():
    # reference: every resample concatenates its drawn runs' detections and scores them from scratch
    rng = np.random.default_rng(11)
    B, T, D = 9, 7, 4
    rec = {"det_match_bev": rng.integers(-1, 3, size=(B, T, D)), "det_valid": rng.uniform(size=(B, T, D)) < 0.8,
           "det_level": rng.integers(0, 4, size=(B, T, D)), "target_level": rng.integers(0, 4, size=(B, T)),
           "det_scores": np.round(rng.uniform(0.05, 1.0, size=(B, T, D)), 1)}  # rounded: many score ties
    mask = rng.uniform(size=(B, T)) < 0.7
    mask[0] = False  # a run without scored frames
    W = evaluation.bootstrap_weights(B, 40, seed=1)
    W[0] = 0.0
    W[0, 0] = B  # a resample made of the empty run only: no counted target, NaN, dropped from the CI
    for diff in (1, 2):
        tp, fp, gtc = evaluation.detection_flags(rec["det_match_bev"], rec["det_valid"], rec["det_level"],
                                                 rec["target_level"], diff)

        def reference(counts):
            idx = np.repeat(np.arange(B), counts.astype(int))
            n_gt = int(sum((gtc[i] & mask[i]).sum() for i in idx))
            if n_gt == 0:
                return np.nan
            cat = lambda a: np.concatenate([a[i][mask[i]].reshape(-1) for i in idx])  # noqa: E731
            return evaluation.ap_from_flags(cat(rec["det_scores"]), cat(tp), cat(fp), n_gt)

        ap, ci, n_gt = evaluation.ap_with_ci(rec, mask, diff, "bev", W, block=7)
        assert ap == pytest.approx(reference(np.ones(B)), abs=1e-12)
        boots = np.array([reference(w) for w in W])
        assert np.isnan(boots[0])
        np.testing.assert_allclose(ci, evaluation.percentile_ci(boots), atol=1e-12)


# ----------------------------------------------------------------------------- input validation


def test_parse_methods_and_config_validation():
    assert evaluation.parse_methods("CROA, pf,croa") == ("croa", "pf")
    with pytest.raises(ValueError, match="unknown method"):
        evaluation.parse_methods("croa,astar")
    with pytest.raises(ValueError, match="no method"):
        evaluation.parse_methods(" , ")
    assert evaluation.chunk_sizes(20, 100, 1) == (1, 20)
    assert evaluation.chunk_sizes(250, 100, 8) == (3, 88)
    assert evaluation.chunk_sizes(3, 100, 8) == (1, 8)


def _cli_main(argv, monkeypatch):
    from croa_jax import cli

    if "evaluate" not in cli.SUBCOMMANDS:  # the lead registers it; keep the test independent of that
        monkeypatch.setitem(cli.SUBCOMMANDS, "evaluate", ("croa_jax.evaluation", "run the paper's evaluation"))
    return cli.main(argv)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--methods", "croa,astar"], "unknown method"),
        (["--methods", ","], "no method"),
        (["--runs", "0"], "--runs"),
        (["--runs", "-3"], "--runs"),
        (["--perception", "lidar"], "--perception"),
        (["--time-limit", "0"], "--time-limit"),
        (["--qp-max-iter", "0"], "--qp-max-iter"),
        (["--dead-end-penalty", "-1"], "--dead-end-penalty"),
        (["--dead-end-penalty", "nan"], "--dead-end-penalty"),
        (["--planner-config", "heading_max=0"], "--planner-config"),
        (["--admm", "sparse_row_nnz=3"], "--admm"),
        (["--start-offset", "1e-5,0"], "--start-offset"),
        (["--start-offset", "nan,0,0"], "--start-offset"),
        (["--start-offset", "a,b,c"], "--start-offset"),
        (["--out", "FILE/sub"], "not a directory"),
        (["--out", "FILE"], "not a directory"),
        (["--out", "/proc/croa-jax-test/out"], "not writable"),
    ],
)
def test_cli_bad_input_exit_code_2_nothing_written(extra, message, tmp_path, monkeypatch, capsys):
    blocker = tmp_path / "blocker.txt"
    blocker.write_text("a file, not a folder")
    out = tmp_path / "results"
    argv = ["evaluate", "--out", str(out), "--no-progress"]
    argv += [str(blocker) + a[4:] if a.startswith("FILE") else a for a in extra]
    before = sorted(p.name for p in tmp_path.iterdir())
    rc = _cli_main(argv, monkeypatch)
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and "error" in err and message in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written, no staging folder left
    assert blocker.read_text() == "a file, not a folder"


# the planners' accelerator settings (PlannerConfig.admm.accelerator_overrides, sorted by field)
GPU_OVERRIDES = (("max_iter", 250), ("pattern_dense_block", False), ("pattern_row_runs", 16), ("refactor_fraction", 0.125))


def test_cli_planner_levers_reach_the_config():
    parser = argparse.ArgumentParser()
    evaluation.add_arguments(parser)
    default = evaluation.config_from_args(parser.parse_args([]))
    assert default.planner == PlannerConfig()
    cfg = evaluation.config_from_args(parser.parse_args(["--qp-max-iter", "100", "--dead-end-penalty", "0"]))
    assert cfg.planner.admm.max_iter == 100 and cfg.planner.dead_end_penalty == 0.0
    # (a cap given on the command line holds on every backend: the accelerator cap 250 is dropped)
    assert cfg.planner.admm == dataclasses.replace(PlannerConfig().admm, max_iter=100,
                                                   accelerator_overrides=GPU_OVERRIDES[1:])
    assert not cfg.planner.admm.inverse_refinement  # the planners' solve, on every backend
    assert cfg.to_dict()["planner"]["dead_end_penalty"] == 0.0  # recorded in results.json's config
    cfg = evaluation.config_from_args(parser.parse_args(["--planner-config", "heading_max=0.3, occlusion_steps=(4, 10)"]))
    assert cfg.planner == dataclasses.replace(PlannerConfig(), heading_max=0.3, occlusion_steps=(4, 10))
    got = evaluation.parse_overrides("batching=vmap, max_iter=100,steps=(5, 10)", "--admm", bare_strings=True)
    assert got == {"batching": "vmap", "max_iter": 100, "steps": (5, 10)}
    with pytest.raises(ValueError, match="--admm: batching='vmap' is not a Python literal"):
        evaluation.parse_overrides("batching=vmap", "--admm")
    for bad, msg in (("heading_max", "k=v"), ("nope=1", "not an overridable"), ("admm=1", "set with --admm"), ("vehicle=1", "not an overridable"),
                     ("heading_max=abc", "not a Python literal"), ("heading_max=-1", "heading_max must be positive")):
        with pytest.raises(ValueError, match=msg):
            evaluation.config_from_args(parser.parse_args(["--planner-config", bad]))
    # --admm: ADMMSettings overrides of the planners' QPs, recorded in results.json's config
    cfg = evaluation.config_from_args(parser.parse_args(["--admm", "sparse_row_nnz=0,tail_elimination=False"]))
    # (dense products of A and the full inverse on every backend; the accelerator cap stays)
    want = dataclasses.replace(PlannerConfig().admm, sparse_row_nnz=0, tail_elimination=False)
    assert want.accelerator_overrides == GPU_OVERRIDES
    assert cfg.planner == dataclasses.replace(PlannerConfig(), admm=want)
    assert cfg.to_dict()["planner"]["admm"]["sparse_row_nnz"] == 0
    cfg = evaluation.config_from_args(parser.parse_args(["--admm", "inverse_refinement=True"]))
    assert cfg.planner.admm.inverse_refinement  # the refined solve back, on every backend
    assert cfg.planner.admm.accelerator_overrides == GPU_OVERRIDES
    cfg = evaluation.config_from_args(parser.parse_args(["--qp-max-iter", "300"]))  # every backend: replaces the 250
    assert cfg.planner.admm.max_iter == 300 and "max_iter" not in dict(cfg.planner.admm.accelerator_overrides)
    cfg = evaluation.config_from_args(parser.parse_args(["--admm", "accelerator_overrides=()"]))
    assert cfg.planner.admm == dataclasses.replace(PlannerConfig().admm, accelerator_overrides=())
    cfg = evaluation.config_from_args(parser.parse_args(["--admm", "batching=vmap", "--qp-max-iter", "100"]))
    assert (cfg.planner.admm.batching, cfg.planner.admm.max_iter) == ("vmap", 100)
    for bad, msg in (("nope=1", "not an ADMMSettings field"), ("sparse_row_nnz=5", "row bound"),
                     ("accelerator_overrides={'sparse_row_nnz': 2}", "row bound"),
                     ("accelerator_overrides={'nope': 2}", "not an ADMMSettings field"),
                     ("inverse_refinement=0", "True or False"), ("alpha=2.5", "alpha must lie"),
                     ("batching=fast", "batching must be")):
        with pytest.raises(ValueError, match=msg):
            evaluation.config_from_args(parser.parse_args(["--admm", bad]))
    with pytest.raises(ValueError, match="once"):
        evaluation.config_from_args(parser.parse_args(["--admm", "max_iter=50", "--qp-max-iter", "100"]))


# ----------------------------------------------------------------------------- closed loop (tiny)

TIME_LIMIT = 0.9  # 9 ticks = 3 planning periods: one jitted segment
PPR = 256  # 64 × 256 rays: a cheap lidar for CI that still sees the target


@pytest.fixture(scope="module")
def tiny():
    """PF in the loop for 2 runs, detector and oracle perception (shared by the tests below)."""
    from croa_jax.lidar_mjx import LidarConfig

    cfg_det = evaluation.EvaluationConfig(time_limit=TIME_LIMIT, lidar=LidarConfig(points_per_ring=PPR),
                                          n_boot=50, n_boot_ap=10)
    cfg_or = evaluation.EvaluationConfig(time_limit=TIME_LIMIT, lidar=LidarConfig(points_per_ring=PPR),
                                         perception="oracle", run_detector=False, n_boot=50, n_boot_ap=10)
    key = jax.random.PRNGKey(0)
    det = evaluation.evaluate(key, ("pf",), 2, cfg_det)
    orc = evaluation.evaluate(key, ("pf",), 2, cfg_or)
    return {"cfg_det": cfg_det, "det": det, "cfg_or": cfg_or, "orc": orc}


@pytest.mark.timeout(300)
def test_records_shapes_and_frame_flags(tiny):
    fr = tiny["det"]["methods"]["pf"]["frames"]
    B, T = 2, 9
    D = evaluation.load_detector().max_detections
    K = tiny["det"]["scenario"]["obstacle_center"].shape[1]
    chex.assert_shape(fr["pose"], (B, T, 3))
    chex.assert_shape(fr["target_points"], (B, T))
    chex.assert_shape(fr["det_boxes_center"], (B, T, D, 3))
    chex.assert_shape(fr["det_match_bev"], (B, T, D))
    chex.assert_shape(fr["track_cov"], (B, T, 2, 2))
    chex.assert_shape(fr["target_box_center"], (B, T, 3))
    np.testing.assert_allclose(fr["time"], np.arange(T) * 0.1, atol=1e-6)
    np.testing.assert_array_equal(fr["detectable"], fr["target_points"] >= 10)
    np.testing.assert_array_equal(fr["occluded"], ~fr["detectable"])
    assert fr["active"].all()  # nobody reaches the target in 0.9 s
    assert not fr["collision"].any() and (fr["clearance"] > 0).all()
    assert (fr["target_points"] <= fr["target_points_alone"]).all()
    assert ((fr["det_match_bev"] >= -1) & (fr["det_match_bev"] <= K)).all()


@pytest.mark.timeout(300)
def test_oracle_vs_detector_perception_plumbing(tiny):
    from croa_jax import lidar_mjx, scenarios, second

    det, orc = tiny["det"], tiny["orc"]
    for k in ("ego_start", "target_center", "obstacle_center"):  # same scenarios in both modes
        np.testing.assert_array_equal(det["scenario"][k], orc["scenario"][k])
    fd, fo = det["methods"]["pf"]["frames"], orc["methods"]["pf"]["frames"]
    sc = orc["scenario"]
    K = sc["obstacle_center"].shape[1]
    # oracle: the planner gets the scenario prior and every ground-truth obstacle
    prior = scenarios.get_scenario("multilane")(jax.random.split(jax.random.PRNGKey(0))[0], 2)
    np.testing.assert_allclose(fo["track_mean"], np.broadcast_to(np.asarray(prior.target_mean)[:, None], fo["track_mean"].shape))
    np.testing.assert_allclose(fo["track_cov"], np.broadcast_to(np.asarray(prior.target_cov)[:, None], fo["track_cov"].shape))
    assert (fo["confirmed_obstacles"] == K).all() and (fo["target_det_index"] == -1).all()
    # same start: the first frame is the same scan in both modes
    np.testing.assert_allclose(fd["pose"][:, 0], fo["pose"][:, 0])
    np.testing.assert_array_equal(fd["target_points"][:, 0], fo["target_points"][:, 0])
    # detector: the recorded frame equals an independent scan + detection at the recorded pose
    cfg = tiny["cfg_det"]
    b, t = 1, 5
    one = prior[b]
    scene = lidar_mjx.build_scene(one)
    scan = lidar_mjx.scan(scene, one, jnp.asarray(fd["pose"][b, t]), cfg.lidar, jax.random.PRNGKey(9))
    assert int(lidar_mjx.target_point_count(scene, scan)) == fd["target_points"][b, t]
    mc, params = second.load_pretrained()
    pts, valid = lidar_mjx.to_point_cloud(scan)
    ref = second.detect(params, pts, mc, valid=valid)
    np.testing.assert_array_equal(np.asarray(ref.valid), fd["det_valid"][b, t])
    v = np.asarray(ref.valid)
    np.testing.assert_allclose(np.asarray(ref.boxes.center)[v], fd["det_boxes_center"][b, t][v], atol=1e-3)
    np.testing.assert_allclose(np.asarray(ref.scores)[v], fd["det_scores"][b, t][v], atol=1e-4)
    # detector: where the tracker associated a detection, the planner's mean is that detection (world frame)
    idx = fd["target_det_index"]
    seen = np.zeros(2, bool)
    for bb in range(2):
        for tt in range(fd["pose"].shape[1]):
            j = idx[bb, tt]
            if j >= 0:
                seen[bb] = True
                c = fd["det_boxes_center"][bb, tt, j]
                x, y, th = fd["pose"][bb, tt]
                world = [x + np.cos(th) * c[0] - np.sin(th) * c[1], y + np.sin(th) * c[0] + np.cos(th) * c[1]]
                np.testing.assert_allclose(fd["track_mean"][bb, tt], world, atol=1e-3)
            elif not seen[bb]:  # before the first detection: the scenario prior
                np.testing.assert_allclose(fd["track_mean"][bb, tt], np.asarray(prior.target_mean)[bb], atol=1e-6)
    assert (fd["confirmed_obstacles"] <= K).all()


@pytest.mark.timeout(300)
def test_cli_writes_results_schema(tiny, tmp_path, monkeypatch, capsys):
    out = tmp_path / "res"
    argv = ["evaluate", "--methods", "pf", "--runs", "2", "--time-limit", str(TIME_LIMIT), "--points-per-ring",
            str(PPR), "--out", str(out), "--no-progress"]
    assert _cli_main(argv, monkeypatch) == 0
    printed = capsys.readouterr().out
    assert "Table 1" in printed and "PF" in printed and "97.1%" in printed  # paper's numbers beside ours
    assert "lidar-guard stops" in printed
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(["results.json", "frames.csv", "table1.md", "trajectories.png", "occlusion_states.png",
                            "target_points_cdf.png", "target_points_bars.png", "unreached_runs.png"])
    assert "| PF |" in (out / "table1.md").read_text()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".croa")]
    res = json.loads((out / "results.json").read_text())
    for key in ("methods", "comparisons", "paper_table1", "config", "machine", "runs", "seed", "perception"):
        assert key in res
    pf = res["methods"]["pf"]
    for key in ("detectable_frames", "frames", "occlusion_ratio", "ap_r40_moderate", "ap_r40_hard", "collisions",
                "stuck_runs", "ci95"):
        assert key in pf, key
    assert set(pf["target_points"]) == {"mean", "median", "top15"}
    assert "mean" in pf["time_to_target"]
    for key in ("detectable_frames", "occlusion_ratio", "target_points_mean", "ap_r40_moderate"):
        assert len(pf["ci95"][key]) == 2
    fr = tiny["det"]["methods"]["pf"]["frames"]
    assert pf["frames"] == int(fr["active"].sum()) == 18
    assert pf["guard_stops"] == int((fr["active"] & fr["guard_stop"]).sum())
    assert pf["safety_stops"] == int((fr["active"] & fr["collision_risk"]).sum())
    assert set(pf["unreached_causes"]) == set(evaluation.UNREACHED_CAUSES)
    assert sum(pf["unreached_causes"].values()) == len(pf["unreached_runs"]) == pf["stuck_runs"]
    assert "Runs that did not reach the target, by cause: PF" in printed
    assert not (fr["guard_stop"] & (fr["control"][..., 0] != 0)).any()  # a guard stop applies speed 0
    assert pf["detectable_frames"] == int((fr["active"] & fr["detectable"]).sum())
    assert pf["occlusion_ratio"] == pytest.approx(1 - pf["detectable_frames"] / pf["frames"])
    assert res["config"]["lidar"]["points_per_ring"] == PPR and res["config"]["perception"] == "detector"
    rows = (out / "frames.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + pf["frames"]
    assert rows[0].split(",") == list(evaluation.CSV_COLUMNS)


def test_unreached_runs_reads_the_cause_from_the_final_standing_stretch():
    B, T = 6, 10
    active = np.ones((B, T), bool)
    active[5, 4:] = False  # run 5 ends after 4 frames
    pose = np.zeros((B, T, 3))
    pose[..., 0] = np.arange(T)[None] + 10 * np.arange(B)[:, None]
    control = np.full((B, T, 2), [3.0, 0.1])
    risk, guard = np.zeros((B, T), bool), np.zeros((B, T), bool)
    clearance = np.full((B, T), 2.0)
    reached = np.array([True, False, False, False, False, False])
    control[1, 6:, 0] = 0.0  # run 1: stands for 4 frames, plans refused in 3 of them
    risk[1, [7, 8, 9]] = True
    risk[1, 2] = True  # a refusal before the stretch does not count
    control[2, 7:, 0] = 0.05  # run 2: creeps below stuck_speed for 3 frames, guard in 2
    guard[2, [8, 9]] = True
    control[3, 5:, 0] = 0.0  # run 3: stands for 5 frames, refused in only 2: the planner's own stop
    risk[3, [8, 9]] = True
    clearance[3, 9] = 0.8
    control[0, 5:, 0] = 0.0  # run 0 reached the target: not listed
    control[5, 2:4, 0] = 0.0  # run 5 stands for its last 2 active frames; later frames are inactive
    control[5, 4:, 0] = 5.0
    got = evaluation.unreached_runs(active, pose, control, risk, guard, clearance, reached, 0.1, 0.1)
    assert [e["run"] for e in got] == [1, 2, 3, 4, 5]
    assert [e["cause"] for e in got] == ["safety_check", "lidar_guard", "planner_stop", "time_limit", "planner_stop"]
    assert [e["standing_frames"] for e in got] == [4, 3, 5, 0, 2]
    assert got[2]["x"] == 39.0 and got[2]["clearance"] == 0.8 and got[2]["time_s"] == pytest.approx(0.9)
    assert got[4]["x"] == 53.0 and got[4]["time_s"] == pytest.approx(0.3)
    with pytest.raises(ValueError, match="inconsistent shapes"):
        evaluation.unreached_runs(active, pose[:, :, :2], control, risk, guard, clearance, reached, 0.1, 0.1)


def test_free_space_rays_are_the_downward_channels_at_the_azimuth_stride():
    from croa_jax.lidar_mjx import LidarConfig

    lidar = LidarConfig(channels=8, points_per_ring=12)
    R = lidar.num_rays
    pts = jnp.arange(2 * R * 4, dtype=jnp.float32).reshape(2, R, 4)
    valid = jnp.asarray(np.random.default_rng(0).uniform(size=(2, R)) < 0.7)
    got_p, got_v = jax.jit(lambda p, v: evaluation._free_space_rays(p, v, lidar, 5))(pts, valid)
    # reference: ray r = i P + j is kept when channel i points down and j is a multiple of the stride
    keep = [i * 12 + j for i in range(8) for j in range(12) if lidar.elevations[i] < 0 and j % 5 == 0]
    chex.assert_shape(got_p, (2, len(keep), 3))
    chex.assert_shape(got_v, (2, len(keep)))
    assert len(keep) == 4 * 3 == evaluation._free_ray_count(lidar, 5)
    np.testing.assert_array_equal(np.asarray(got_p), np.asarray(pts)[:, keep, :3])
    np.testing.assert_array_equal(np.asarray(got_v), np.asarray(valid)[:, keep])


@pytest.mark.timeout(300)
def test_memory_records_and_detection_screening(tiny):
    tc = tiny["cfg_det"].tracker
    fd = tiny["det"]["methods"]["pf"]["frames"]
    S = tiny["det"]["scenario"]["obstacle_center"].shape[1]
    B, T = fd["pose"].shape[:2]
    chex.assert_shape(fd["memory_hits"], (B, T, S))
    chex.assert_shape(fd["memory_boxes_center"], (B, T, S, 3))
    # the planner gets exactly the confirmed slots
    np.testing.assert_array_equal(fd["confirmed_obstacles"], (fd["memory_hits"] >= tc.min_hits).sum(-1))
    assert fd["memory_hits"].max() > tc.min_hits  # obstacles are seen and remembered within 0.9 s
    # every occupied slot's box has a plausible size (a running mean of screened detections)
    occ = fd["memory_hits"] > 0
    size = fd["memory_boxes_size"][occ]
    assert ((size >= np.array(tc.min_size) - 1e-5) & (size <= np.array(tc.max_size) + 1e-5)).all()
    # a detection associated with the target (if any in these 0.9 s: it is mostly hidden) passed the screening
    j = fd["target_det_index"]
    b, t = np.nonzero(j >= 0)
    assert (fd["det_scores"][b, t, j[b, t]] >= tc.score_threshold).all()
    assert (j[b, t] < tc.max_candidates).all()
    # oracle mode: the memory is unused
    fo = tiny["orc"]["methods"]["pf"]["frames"]
    assert (fo["memory_hits"] == 0).all()


@pytest.mark.timeout(400)
def test_vmap_strategy_equals_map_strategy_with_ended_runs(tiny):
    """The accelerator path (vmap over runs) gives the CPU path's (lax.map + cond, ended runs skipped) results."""
    import dataclasses

    from croa_jax import scenarios

    key = jax.random.PRNGKey(0)
    sc = scenarios.get_scenario("multilane")(jax.random.split(key)[0], 2)
    d0 = np.linalg.norm(np.asarray(sc.target.center[:, :2]) - np.asarray(sc.ego[:, :2]), axis=1)
    # the closer run reaches the target after a few ticks, so later ticks of that run are skipped by "map"
    base = dataclasses.replace(tiny["cfg_det"], reach_distance=float(d0.min() - 1.0))
    assert evaluation.resolve_strategy(base.strategy) == "map"  # the CPU path
    res = {s: evaluation.evaluate(key, ("pf",), 2, dataclasses.replace(base, strategy=s))["methods"]["pf"]
           for s in ("map", "vmap")}
    ref, got = res["map"]["frames"], res["vmap"]["frames"]
    act = ref["active"]
    assert not act.all() and act[:, 0].all()  # a run ended within the 0.9 s
    np.testing.assert_array_equal(got["active"], act)
    for k in ("reached", "time_to_target", "stuck_stop"):
        np.testing.assert_array_equal(res["vmap"]["runs"][k], res["map"]["runs"][k], err_msg=k)
    assert res["map"]["runs"]["reached"].any()
    for k in ("target_points", "det_valid", "det_match_bev", "confirmed_obstacles", "target_det_index",
              "memory_hits"):
        np.testing.assert_array_equal(got[k][act], ref[k][act], err_msg=k)
    for k in ("pose", "control", "track_mean", "memory_boxes_center", "clearance"):
        np.testing.assert_allclose(got[k][act], ref[k][act], atol=1e-3, err_msg=k)
    v = ref["det_valid"] & act[..., None]
    np.testing.assert_allclose(got["det_scores"][v], ref["det_scores"][v], atol=1e-4)
    # skipped ticks record the pose where the run ended, the same on both paths
    for b in range(2):
        idle = ref["pose"][b][~act[b]]
        np.testing.assert_allclose(idle, np.broadcast_to(idle[:1], idle.shape), atol=1e-6)
        np.testing.assert_allclose(got["pose"][b][~act[b]], idle, atol=1e-3)
    with pytest.raises(ValueError, match="strategy"):
        evaluation.EvaluationConfig(strategy="pmap")
    # start_offset shifts every run's initial ego pose after the draw (the sensitivity studies' lever)
    # (evaluate runs draw_scenarios: the unshifted draw is the scenario recorded above, first pose included)
    np.testing.assert_allclose(ref["pose"][:, 0], np.asarray(sc.ego), atol=1e-6)
    off = (0.25, -0.125, 0.01)
    for cfg, want in ((base, np.asarray(sc.ego)), (dataclasses.replace(base, start_offset=off), np.asarray(sc.ego) + off)):
        drawn, run_keys = evaluation.draw_scenarios(key, 2, cfg)
        chex.assert_shape([drawn.ego, run_keys], [(2, 3), (2, 2)])
        np.testing.assert_allclose(np.asarray(drawn.ego), want, rtol=0, atol=1e-7)
        np.testing.assert_array_equal(np.asarray(drawn.target.center), np.asarray(sc.target.center))
        np.testing.assert_array_equal(np.asarray(run_keys), np.asarray(jax.random.split(jax.random.split(key)[1], 2)))
    assert evaluation.EvaluationConfig(start_offset=[1, 0, 0]).start_offset == (1.0, 0.0, 0.0)  # hashable tuple
    for bad in ((0.0, 0.0), (0.0, float("nan"), 0.0), (True, 0.0, 0.0), "1,0,0"):
        with pytest.raises(ValueError, match="start_offset"):
            evaluation.EvaluationConfig(start_offset=bad)
    parser = argparse.ArgumentParser()
    evaluation.add_arguments(parser)
    assert evaluation.config_from_args(parser.parse_args(["--start-offset=-1e-5, 0,2e-6"])).start_offset == (-1e-5, 0.0, 2e-6)
    assert evaluation.config_from_args(parser.parse_args([])).start_offset == (0.0, 0.0, 0.0)
    # on an accelerator backend "auto" senses in chunks (the planner then runs with "vmap")
    from unittest import mock

    with mock.patch.object(evaluation.jax, "default_backend", return_value="gpu"):
        assert evaluation.resolve_strategy("auto") == "chunks"
        assert evaluation.resolve_strategy("vmap") == "vmap"
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="guard_margin"):
            evaluation.EvaluationConfig(guard_margin=bad)
        with pytest.raises(ValueError, match="guard_min_height"):
            evaluation.EvaluationConfig(guard_min_height=bad)


def test_compile_cache_stores_programs_and_rejects_a_file(tmp_path):
    # in a subprocess: the cache setting is process-wide and must not leak into the other tests
    code = ("import sys, jax, jax.numpy as jnp\n"
            "from croa_jax.evaluation import enable_compile_cache\n"
            "enable_compile_cache(sys.argv[1])\n"
            "print(jax.jit(lambda x: jnp.sin(x) * 2.0)(jnp.arange(3.0)).sum())\n")
    cache = tmp_path / "xla"
    subprocess.run([sys.executable, "-c", code, str(cache)], check=True, capture_output=True, timeout=300)
    assert any(cache.iterdir()), "no compiled program was written to the cache"
    bad = tmp_path / "file"
    bad.write_text("x")
    with pytest.raises(ValueError, match="not a folder"):
        evaluation.enable_compile_cache(bad)
