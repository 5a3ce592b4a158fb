"""Plumbing of the benchmark runner (issue 9): entry schema, goal/met logic, robustness, report.

No timed assertion here (speed goals live in benchmarks/); the runner is
exercised on tiny fake benchmark modules written to a temporary folder.
"""

from __future__ import annotations

import json
import math
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks import __main__ as runner  # noqa: E402
from benchmarks import common, plotting, report  # noqa: E402

MACHINE_CPU = "CPU: Test CPU, 2 cores (jax 0)"
MACHINE_GPU = "GPU: 1x NVIDIA H100 80GB HBM3 (+16 CPU cores, jax 0)"


# ------------------------------------------------------------------ goal parsing and met logic
@pytest.mark.parametrize(
    "text,expected",
    [
        ("<= 5 ms", ("<=", 5.0, "ms")),
        ("≤ 50 ms per scan on the 2-core CPU (small)", ("<=", 50.0, "ms per scan on the 2-core CPU (small)")),
        (">= 2.5e7 rays/s", (">=", 2.5e7, "rays/s")),
        ("≥ 1,000 scans/s on an H100", (">=", 1000.0, "scans/s on an H100")),
        (">= 10", (">=", 10.0, "")),
        ("<= 300.0 s", ("<=", 300.0, "s")),
    ],
)
def test_parse_goal(text, expected):
    assert common.parse_goal(text) == expected


@pytest.mark.parametrize("text", [None, "", "fast", "about 5 ms", 5.0])
def test_parse_goal_rejects_non_goals(text):
    assert common.parse_goal(text) is None


def test_goal_met_and_shortfall():
    assert common.goal_met(4.0, "<= 5 ms", "ms") is True
    assert common.goal_met(6.0, "<= 5 ms", "ms") is False
    assert common.goal_met(5.0, "< 5 ms", "ms") is False
    # units are converted between time units: 0.004 s <= 5 ms
    assert common.goal_met(0.004, "<= 5 ms", "s") is True
    assert common.goal_met(0.006, "<= 5 ms", "s") is False
    assert common.goal_met(3e7, ">= 2.5e7 rays/s", "rays/s") is True
    assert common.goal_met(2e7, ">= 2.5e7 rays/s", "rays/s") is False
    assert common.goal_met(None, "<= 5 ms", "ms") is None
    assert common.goal_met(float("nan"), "<= 5 ms", "ms") is None
    assert common.goal_met(1.0, "fast", "ms") is None
    # shortfall: factor off the goal, > 1 = missed
    assert common.shortfall(20.0, "<= 10 ms", "ms") == pytest.approx(2.0)
    assert common.shortfall(5e4, ">= 1e5 QPs/s", "QPs/s") == pytest.approx(2.0)
    assert common.shortfall(2e5, ">= 1e5", None) == pytest.approx(0.5)
    assert common.shortfall(0.0, ">= 1e5", None) == math.inf


def test_ratio_is_times_better_than_reference():
    assert common.ratio_of(2.0, 10.0, "ms") == pytest.approx(5.0)  # 5x faster than the reference
    assert common.ratio_of(10.0, 2.0, "rays/s") == pytest.approx(5.0)
    assert common.ratio_of(1.0, None, "ms") is None
    assert common.ratio_of(0.0, 1.0, "ms") is None


def test_make_entry_schema_and_auto_met():
    e = common.make_entry("x", 4.0, "ms", "ref", 8.0, "<= 5 ms", "auto", machine=MACHINE_CPU, iters=12)
    assert tuple(k for k in common.ENTRY_KEYS) == tuple(list(e)[: len(common.ENTRY_KEYS)])
    assert e["ratio"] == pytest.approx(2.0) and e["met"] is True and e["iters"] == 12
    json.dumps(e)  # JSON-serialisable
    e2 = common.make_entry("y", 6.0, "ms", goal="<= 5 ms", met=None, machine=MACHINE_CPU)
    assert e2["met"] is None  # a goal for another machine stays unjudged


def test_normalize_entry_relabels_and_adds_shortfall():
    raw = {"name": "planner_step_ms/croa", "machine": "cpu:x86_64 x1", "value": 20.0, "unit": "ms",
           "reference": "cvxpy", "reference_value": 100.0, "ratio": 123.0, "goal": "<= 10 ms", "met": False}
    e = common.normalize_entry(raw, MACHINE_CPU, module="bench_planner")
    assert set(common.ENTRY_KEYS) <= set(e)
    assert e["machine"] == MACHINE_CPU and e["machine_module"] == "cpu:x86_64 x1"
    assert e["ratio"] == pytest.approx(5.0)  # recomputed with the suite's one definition
    assert e["shortfall"] == pytest.approx(2.0)
    with pytest.raises(ValueError):
        common.normalize_entry({"value": 1}, MACHINE_CPU)
    # a goal on the ratio ("ratio >= 1") is measured on the ratio
    raw2 = {"name": "tuning_value_and_grad_s", "value": 8.0, "unit": "s", "reference_value": 4.0,
            "goal": "ratio >= 1", "met": False}
    assert common.normalize_entry(raw2, MACHINE_CPU)["shortfall"] == pytest.approx(2.0)
    # a speed-up goal on a rate entry ("≥ 20x") and a goal naming the reference ("≥ osqp") use the ratio
    raw3 = {"name": "qp_vs_cvxpy", "value": 355.0, "unit": "QP/s", "reference_value": 62.6, "goal": ">= 20x",
            "met": False}
    assert common.normalize_entry(raw3, MACHINE_CPU)["shortfall"] == pytest.approx(20 / (355 / 62.6))
    raw4 = {"name": "qp_warm", "value": 355.0, "unit": "QP/s", "reference_value": 2406.0, "goal": ">= osqp",
            "met": False}
    assert common.normalize_entry(raw4, MACHINE_CPU)["shortfall"] == pytest.approx(2406 / 355)


def test_parse_lines_separates_entries_from_other_json():
    text = "\n".join([
        "compiling...",
        json.dumps({"name": "a", "value": 1.0, "unit": "s"}),
        json.dumps({"method": "croa", "frames": 10}),
        "{not json",
    ])
    entries, infos = common.parse_lines(text)
    assert [e["name"] for e in entries] == ["a"] and infos == [{"method": "croa", "frames": 10}]


def test_time_call_separates_compile_and_reports_median():
    import jax
    import jax.numpy as jnp

    fn = jax.jit(lambda x: jnp.sin(x) * 2.0)
    t = common.time_call(fn, jnp.ones(8), repeats=5)
    assert t.repeats == 5 and t.compile_s > 0 and 0 < t.min_s <= t.median_s
    # a function compiled before still reports a real compile (caches cleared), unless asked not to
    again = common.time_call(fn, jnp.ones(8), repeats=2)
    cached = common.time_call(fn, jnp.ones(8), repeats=2, fresh_compile=False)
    assert again.compile_s > 5 * cached.compile_s
    calls = []
    t2 = common.time_call(lambda: calls.append(1), repeats=3)  # plain callable: first call is the warm-up
    assert len(calls) == 4 and t2.repeats == 3
    with pytest.raises(ValueError):
        common.time_call(fn, jnp.ones(8), repeats=0)


def test_time_calls_interleaved_alternates_the_calls_and_times_each():
    import jax
    import jax.numpy as jnp

    calls = []
    fns = {"a": lambda x: calls.append("a"), "b": lambda x: calls.append("b"),
           "jit": jax.jit(lambda x: jnp.cos(x) + 1.0)}
    out = common.time_calls_interleaved(fns, jnp.ones(4), repeats=3)
    assert list(out) == ["a", "b", "jit"]
    assert calls == ["a", "b"] + ["a", "b"] * 3  # the warm-up call of each, then one call a round, in turn
    for t in out.values():
        assert t.repeats == 3 and 0 < t.min_s <= t.median_s and t.compile_s >= 0
    assert out["jit"].compile_s > 10 * out["jit"].median_s  # a real compilation, kept out of the rounds
    with pytest.raises(ValueError):
        common.time_calls_interleaved(fns, jnp.ones(4), repeats=0)


@pytest.mark.parametrize("module", ["bench_planner", "bench_admm_qp"])
@pytest.mark.parametrize("argv", [["--host-devices", "2", "--split-devices", "1"],
                                  ["--host-devices", "2", "--split-devices", "4"],
                                  ["--host-devices", "4", "--split-devices", "2,x"]])
def test_split_devices_is_checked_before_any_work(module, argv, capsys):
    import importlib

    bench = importlib.import_module(f"benchmarks.{module}")
    with pytest.raises(SystemExit) as err:
        bench.main(argv)
    assert err.value.code == 2 and "--split-devices" in capsys.readouterr().err


def test_accuracy_matched_pick_holds_the_median_and_optionally_the_p90():
    """bench_admm_qp's matched entries pick the fastest setting at least as accurate as the reference: in
    the median alone, or in the median and the 90th percentile of the QPs' control errors."""
    from benchmarks import bench_admm_qp as bench

    pts = [{"setting": "fast, loose", "qps_per_s": 900.0, "u_err_median": 0.05, "u_err_p90": 0.10},
           {"setting": "median only", "qps_per_s": 700.0, "u_err_median": 0.02, "u_err_p90": 0.12},
           {"setting": "both", "qps_per_s": 400.0, "u_err_median": 0.025, "u_err_p90": 0.07},
           {"setting": "slow, tight", "qps_per_s": 100.0, "u_err_median": 0.001, "u_err_p90": 0.01}]
    assert bench._cheapest_at_least_as_accurate(pts, 0.027)["setting"] == "median only"
    assert bench._cheapest_at_least_as_accurate(pts, 0.027, 0.079)["setting"] == "both"
    assert bench._cheapest_at_least_as_accurate(pts, 0.0273, 0.005) is None
    assert bench._cheapest_at_least_as_accurate(pts, 0.05)["setting"] == "fast, loose"  # ties count as matched


def test_machine_label_names_cpu_model_and_cores(tmp_path):
    label = common.machine_label()
    assert label.startswith("CPU: ") and f"{common.cpu_cores()} cores" in label
    assert common.machine_kind(label) == "cpu" and common.machine_kind(MACHINE_GPU) == "gpu"
    # a virtual machine's bare vendor name gets its family (two such hosts differed 2× in speed)
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\ncpu family\t: 26\nmodel\t\t: 2\nmodel name\t: AMD EPYC\n\nprocessor\t: 1\n")
    assert common.cpu_model(str(info)) == "AMD EPYC (family 26)"
    info.write_text("cpu family\t: 6\nmodel name\t: Intel(R) Xeon(R) Platinum 8375C CPU @ 2.90GHz\n")
    assert common.cpu_model(str(info)) == "Intel(R) Xeon(R) Platinum 8375C CPU @ 2.90GHz"


# ------------------------------------------------------------------ issue-9 checklist
def _e(name, value, unit, machine=MACHINE_CPU, **kw):
    return common.make_entry(name, value, unit, machine=machine, **kw)


def test_check_goal_best_value_machine_kind_and_status():
    g = next(g for g in runner.ISSUE9_GOALS if g.key == "lidar_gpu_rate")
    entries = [
        _e("lidar_rays_per_s/boxes/scenes=1/boxes=16", 1e9, "rays/s", MACHINE_GPU),
        _e("lidar_rays_per_s/boxes/scenes=64/boxes=16", 4e9, "rays/s", MACHINE_GPU),
        _e("lidar_rays_per_s/boxes/scenes=8/boxes=16", 9e10, "rays/s", MACHINE_CPU),  # wrong machine kind
    ]
    r = runner.check_goal(g, entries)
    assert r["status"] == "missed" and r["value"] == 4e9 and r["shortfall"] == pytest.approx(2.5)
    entries.append(_e("lidar_rays_per_s/boxes/scenes=4096/boxes=16", 2e10, "rays/s", MACHINE_GPU))
    assert runner.check_goal(g, entries)["status"] == "met"
    assert runner.check_goal(g, [entries[2]])["status"] == "not measured"
    # an upper-bound goal takes the smallest value; time units are converted
    g2 = next(g for g in runner.ISSUE9_GOALS if g.key == "eval_cpu_wall")
    r2 = runner.check_goal(g2, [_e("evaluate_wall_s (4 methods x 20 runs, detector, 1024 pts/ring)", 6.0, "min")])
    assert r2["status"] == "missed" and r2["value"] == pytest.approx(360.0)
    # a goal on the ratio to the reference (CROA step vs cvxpy)
    g3 = next(g for g in runner.ISSUE9_GOALS if g.key == "planner_cpu_vs_cvxpy")
    r3 = runner.check_goal(g3, [_e("planner_step_ms/croa", 20.0, "ms", reference="cvxpy", reference_value=200.0)])
    assert r3["status"] == "missed" and r3["value"] == pytest.approx(10.0) and r3["shortfall"] == pytest.approx(2.0)
    # an error entry never counts as a measurement
    err = common.error_entry("bench_lidar: failed", "boom", MACHINE_GPU)
    assert runner.check_goal(g, [err])["status"] == "not measured"
    # an entry marked counts_for_goal=False (a QP rate at a lower iteration cap) is skipped
    capped = _e("lidar_rays_per_s/boxes/scenes=8192/boxes=16", 5e10, "rays/s", MACHINE_GPU, counts_for_goal=False)
    assert runner.check_goal(g, entries + [capped])["value"] == 2e10
    table = runner.goals_table(entries, {"multi_gpu_scaling": "withheld"})
    assert "not measured: withheld" in table and table.count("\n") == len(runner.ISSUE9_GOALS) + 2


def test_check_goal_judges_on_the_card_it_names():
    """A goal naming a card (the H100 rates) is judged on that card's entries where any exist, even when
    another card's figure is better; with none, on the other card's, and the table says so."""
    g = next(g for g in runner.ISSUE9_GOALS if g.key == "planner_gpu_rate")
    assert g.card == "H100"
    h200 = "GPU: 1x NVIDIA H200 (+16 CPU cores, jax 0)"
    faster = _e("planner_throughput/croa/B=4096", 1.2e5, "scenario-steps/s", h200)
    slower = _e("planner_throughput/croa/B=4096", 8e4, "scenario-steps/s", MACHINE_GPU)
    r = runner.check_goal(g, [faster, slower])
    assert (r["status"], r["value"], r["machine"], r["other_card"]) == ("missed", 8e4, MACHINE_GPU, False)
    r = runner.check_goal(g, [faster])
    assert (r["status"], r["machine"], r["other_card"]) == ("met", h200, True)
    row = next(line for line in runner.goals_table([faster]).splitlines() if line.startswith(f"| {g.text} "))
    assert "met (no H100 figure: judged on another card)" in row
    cpu_goal = next(g for g in runner.ISSUE9_GOALS if g.key == "planner_cpu_latency")
    assert runner.check_goal(cpu_goal, [_e("planner_step_ms/croa", 4.0, "ms")])["other_card"] is False


# ------------------------------------------------------------------ the runner on fake modules
@pytest.fixture()
def fake_bench(tmp_path, monkeypatch):
    """Three fake modules in a temporary benchmarks folder: one fine, one crashing, one hanging."""
    pkg = tmp_path / "benchmarks"
    pkg.mkdir()
    for f in ("__init__.py", "common.py"):
        (pkg / f).write_text((ROOT / "benchmarks" / f).read_text())
    (pkg / "bench_ok.py").write_text(textwrap.dedent("""
        import json, sys
        def main(argv=None):
            argv = sys.argv[1:] if argv is None else argv
            print("some log line")
            for b in (1, 4):
                print(json.dumps({"name": f"admm_qp_qps_per_s/B={b}", "machine": "m", "value": 10.0 * b,
                                  "unit": "QPs/s", "reference": "osqp", "reference_value": 5.0, "ratio": None,
                                  "goal": ">= 1e5", "met": None, "argv": argv}))
        if __name__ == "__main__":
            main()
        """))
    (pkg / "bench_crash.py").write_text(textwrap.dedent("""
        import json
        print(json.dumps({"name": "partial", "machine": "m", "value": 1.0, "unit": "s", "reference": None,
                          "reference_value": None, "ratio": None, "goal": None, "met": None}), flush=True)
        raise RuntimeError("planted failure")
        """))
    (pkg / "bench_hang.py").write_text("import time\nprint('{\"name\": \"h\", \"value\": 2.0}', flush=True)\n"
                                       "time.sleep(60)\n")
    monkeypatch.setattr(runner, "ROOT", tmp_path)
    monkeypatch.setattr(runner, "BENCH_DIR", pkg)
    plans = {
        "ok": runner.Plan("bench_ok", ["--quick"], [], [["--device", "1"], ["--device", "2"]]),
        "crash": runner.Plan("bench_crash", [], [], []),
        "hang": runner.Plan("bench_hang", [], [], [], timeout_quick=3,
                            timeout_entry={"quick": ("evaluate_wall_s (hang)", "<= 2 s")}),
        "missing": runner.Plan("bench_missing", [], [], []),
    }
    monkeypatch.setattr(runner, "PLANS", plans)
    return tmp_path


@pytest.mark.timeout(120)
def test_runner_end_to_end_is_robust(fake_bench, tmp_path):
    out = tmp_path / "res" / "results.json"
    rc = runner.main(["--quick", "--out", str(out), "--no-plots", "--logs", str(tmp_path / "logs")])
    assert rc == 0
    entries = json.loads(out.read_text())
    assert isinstance(entries, list)
    for e in entries:
        assert set(common.ENTRY_KEYS) <= set(e)
        json.dumps(e)
    names = [e["name"] for e in entries]
    ok = [e for e in entries if e["name"].startswith("admm_qp")]
    assert [e["value"] for e in ok] == [10.0, 40.0] and ok[0]["argv"] == ["--quick"]
    assert all(e["machine"] == entries[0]["machine"] and e["machine_module"] == "m" for e in ok)
    assert ok[0]["ratio"] == pytest.approx(2.0)
    # the crashing module keeps its partial output and adds an error entry; the hang is cut off
    assert "partial" in names and "h" in names
    errs = {e["name"]: e["error"] for e in entries if e.get("error")}
    assert "planted failure" in errs["bench_crash: failed"]
    assert "timed out" in errs["bench_hang: failed"]
    assert "does not exist" in errs["bench_missing: not run"]
    # a cut-off wall-time module records its goal as missed with the wall time as a lower bound
    cut = next(e for e in entries if e["name"] == "evaluate_wall_s (hang)")
    assert cut["met"] is False and cut["lower_bound"] and cut["value"] >= 3 and cut["shortfall"] >= 1.5
    md = out.with_suffix(".md").read_text()
    assert "| admm_qp_qps_per_s/B=4 |" in md and "ERROR" in md
    meta = json.loads(out.with_suffix(".meta.json").read_text())
    assert [m["status"] for m in meta["modules"]] == ["ok", "error", "timeout", "missing"]
    assert len(meta["load_start"]) == 3
    assert (tmp_path / "logs" / "bench_crash.quick.log").exists()
    # --only picks modules; an unknown one is a clear error
    rc = runner.main(["--device", "--only", "ok", "--out", str(out), "--no-plots"])
    dev = json.loads(out.read_text())
    assert rc == 0 and [e["argv"] for e in dev] == [["--device", "1"]] * 2 + [["--device", "2"]] * 2  # a sweep
    with pytest.raises(ValueError, match="unknown benchmark"):
        runner.main(["--only", "nope", "--out", str(out)])


def test_profile_spec_parsing():
    cmd = runner.profile_command("planner:1024:inverse:notrace", "/tmp/x")
    assert cmd[1:] == ["-m", "benchmarks.profile_stage", "--stage", "planner", "--out", "/tmp/x", "--batch", "1024",
                       "--linear-solver", "inverse", "--no-trace"]
    assert runner.profile_command("evaluation", "o")[-2:] == ["--out", "o"]
    for bad in ("lidar:4", "planner:x", "planner:1:2:3:4"):
        with pytest.raises(ValueError):
            runner.profile_command(bad, "o")


def test_plots_and_report(tmp_path):
    entries = [
        _e("lidar_rays_per_s/boxes/scenes=1/boxes=16", 1e8, "rays/s"),
        _e("lidar_rays_per_s/boxes/scenes=8/boxes=16", 3e8, "rays/s"),
        _e("admm_qp_qps_per_s/B=1", 1e3, "QPs/s", MACHINE_GPU),
        _e("admm_qp_qps_per_s/B=64", 5e4, "QPs/s", MACHINE_GPU),
        _e("planner_steps_per_s/croa/B=64", 6400.0, "scenario-steps/s"),
        _e("evaluate_wall_s (4 methods x 20 runs, detector, 1024 pts/ring)", 100.0, "s"),
        dict(_e("admm_qp/planner_croa/osqp_sweep/eps_x1", 290.0, "QP/s"), u_err_median=0.032, batch=128),
        dict(_e("admm_qp/planner_croa/ours_sweep/planner [1 device]", 380.0, "QP/s"), u_err_median=0.056, batch=128),
        dict(_e("admm_qp/planner_croa/ours_sweep/planner [2 CPU devices]", 820.0, "QP/s"), u_err_median=0.056,
             batch=128),
        dict(_e("admm_qp/planner_croa/batched_warm_matched_to_osqp", 250.0, "QP/s"), batch=128),
        # a second, slower run of the same setting: the plot keeps the fastest
        dict(_e("admm_qp/planner_croa/ours_sweep/planner [2 CPU devices]", 610.0, "QP/s"), u_err_median=0.056,
             batch=128),
    ]
    c = plotting.curves(entries)
    mc = plotting._short_machine(MACHINE_CPU)
    assert c["qp_accuracy"] == {(mc, "OSQP, sequential"): [(0.032, 290.0)], (mc, "ADMM [1 device]"): [(0.056, 380.0)],
                                (mc, "ADMM [2 CPU devices]"): [(0.056, 820.0)]}
    assert not any("sweep" in series or "matched" in series for _, series in c["qp"])
    assert c["lidar"][(plotting._short_machine(MACHINE_CPU), "lidar_rays_per_s/boxes/boxes=16")] == [
        (1, 1e8), (8, 3e8)]
    assert list(c["planner"].values()) == [[(64, pytest.approx(10.0))]]  # 64 steps / 6400 per s = 10 ms
    assert list(c["evaluation"].values()) == [[(1, pytest.approx(0.8))]]
    res = tmp_path / "results_cpu.json"
    res.write_text(json.dumps(entries))
    notes = tmp_path / "notes.md"
    notes.write_text("## Notes\n\nplanted note\n")
    md = report.write_report([res, tmp_path / "absent.json"], tmp_path / "REPORT.md", notes, tmp_path / "plots")
    text = md.read_text()
    assert "planted note" in text and "## Issue 9 goals" in text and "lidar_rays_vs_scenes.png" in text
    # a record without the runner's meta (wall time, load averages) gets no invented "0 s" / "None"
    assert "total wall time" not in text and "load average" not in text
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "evaluation_runs_vs_devices.png", "lidar_rays_vs_scenes.png", "planner_latency_vs_batch.png",
        "qp_accuracy_vs_rate.png", "qp_solves_vs_batch.png"]  # no labelled planner run: no planner_variants.png


def test_scaling_plots_move_labelled_runs_to_bars(tmp_path):
    """Planner: one curve per machine and device split (best ms at each B); labelled runs, variants and profiles
    as bars. QP rates: the same split, curves keeping every unlabelled point."""
    amd = "CPU: AMD EPYC, 2 cores, 2 XLA host devices (jax 0)"
    entries = [
        _e("planner_throughput/croa/B=1024 [before: abc, pair 1]", 512.0, "scenario-steps/s", amd),  # 2,000 ms
        _e("planner_throughput/croa/B=1024 [after: def, pair 1]", 1024.0, "scenario-steps/s", amd),  # 1,000 ms
        _e("planner_throughput/croa/B=1024 [2 CPU devices] [after: def, pair 1]", 2048.0, "scenario-steps/s", amd),
        _e("planner_throughput/croa/B=1", 200.0, "scenario-steps/s", amd),  # 5 ms, no label
        _e("planner_throughput_variant/croa/B=1024 [admm max_iter=100]", 4096.0, "scenario-steps/s", amd),
        _e("profile/planner_tail3_B1024", 8192.0, "scenario-steps/s", amd),
    ]
    c = plotting.curves(entries)
    mach = plotting._short_machine(amd)
    assert mach == "CPU: AMD EPYC, 2 cores"  # the device split lives in the series, not the machine
    assert c["planner"] == {
        (mach, "planner_throughput/croa"): [(1, pytest.approx(5.0)), (1024, pytest.approx(1000.0))],
        (mach, "planner_throughput/croa [2 CPU devices]"): [(1024, pytest.approx(500.0))],
    }  # the variant (250 ms) and the profile (125 ms) are faster but are not the default: no curve point
    bars = c["planner_variants"]
    assert list(bars) == [(mach, 1024)]  # the unlabelled B = 1 run is a curve point only
    assert [label for label, _ in bars[(mach, 1024)]] == [
        "profile/planner_tail3", "planner_throughput_variant/croa [admm max_iter=100]",
        "planner_throughput/croa [2 CPU devices] [after: def, pair 1]", "planner_throughput/croa [after: def, pair 1]",
        "planner_throughput/croa [before: abc, pair 1]"]  # fastest first
    qp = [_e("admm_qp/planner_croa/batched_warm_rate/B=4096 [planner]", 5e4, "QP/s", MACHINE_GPU),
          _e("admm_qp/planner_croa/batched_warm_rate/B=4096 [max_iter=250]", 6e4, "QP/s", MACHINE_GPU),
          _e("profile/qp_cholesky_B4096", 1e4, "QP/s", MACHINE_GPU),
          _e("admm_qp/random_n40_m60/batched_cold/B=4096", 9e3, "QP/s", MACHINE_GPU)]
    c = plotting.curves(entries + qp)
    gpu = plotting._short_machine(MACHINE_GPU)
    assert c["qp"] == {(gpu, "admm_qp/random_n40_m60/batched_cold"): [(4096, 9e3)]}
    assert c["qp_variants"] == {(gpu, 4096): [("admm_qp/planner_croa/batched_warm_rate [max_iter=250]", 6e4),
                                              ("admm_qp/planner_croa/batched_warm_rate [planner]", 5e4),
                                              ("profile/qp_cholesky", 1e4)]}  # fastest first
    paths = plotting.write_plots(entries + qp, tmp_path)
    assert sorted(p.name for p in paths) == ["planner_latency_vs_batch.png", "planner_variants.png",
                                             "qp_solves_vs_batch.png", "qp_variants.png"]


def test_cli_wrapper_parses_and_lists(capsys):
    """``croa-jax bench`` (croa_jax.bench) exposes the runner's options and runs it."""
    import argparse

    from croa_jax import bench

    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    args = p.parse_args(["--quick", "--list"])
    assert bench.run(args) == 0
    out = capsys.readouterr().out
    assert "bench_evaluation" in out and out.index("bench_evaluation") < out.index("bench_lidar")  # quick order
    with pytest.raises(ValueError, match="bad --profile"):
        bench.run(p.parse_args(["--profile", "nope", "--list"]))


def test_collision_details_name_the_runs_and_what_the_planner_had():
    from benchmarks import bench_evaluation

    B, T, S, K = 3, 5, 2, 2
    col = np.zeros((B, T), bool)
    col[1, 3:] = True
    col[2, 4] = True
    active = np.ones((B, T), bool)
    active[2, 4] = False  # a frame after the run ended does not count
    frames = {"collision": col, "active": active, "pose": np.arange(B * T * 3, dtype=float).reshape(B, T, 3),
              "clearance": np.ones((B, T)), "collision_risk": np.zeros((B, T), bool),
              "confirmed_obstacles": np.full((B, T), 1), "memory_hits": np.tile([[5, 0]], (B, T, 1)),
              "memory_boxes_center": np.ones((B, T, S, 3)), "memory_boxes_size": np.ones((B, T, S, 3)),
              "memory_boxes_yaw": np.zeros((B, T, S))}
    scen = {"obstacle_center": np.zeros((B, K, 3)), "obstacle_size": np.ones((B, K, 3)),
            "obstacle_yaw": np.zeros((B, K)), "target_center": np.zeros((B, 3))}
    out = bench_evaluation.collision_details({"methods": {"pf": {"frames": frames}}, "scenario": scen}, "pf")
    assert [d["collision_run"] for d in out] == [1]
    assert out[0]["tick"] == 3 and out[0]["frames"] == 2
    assert out[0]["pose"] == frames["pose"][1, 3].tolist()
    assert len(out[0]["memory"]) == 1 and len(out[0]["obstacles"]) == K
    json.dumps(out)


# ------------------------------------------------------------------ paired comparison of evaluate runs
def test_per_run_summary_and_paired_comparison(tmp_path):
    """benchmarks/per_run_summary.py counts a frames.csv (evaluation.CSV_COLUMNS) per method and run,
    and benchmarks/paired_runs.py gives the paired occlusion difference computed by hand."""
    from benchmarks import paired_runs, per_run_summary
    from croa_jax.evaluation import CSV_COLUMNS

    def frames(path, rows):  # rows: (method, run, detectable, occluded, collision_risk)
        with open(path, "w") as fh:
            fh.write(",".join(CSV_COLUMNS) + "\n")
            for m, r, det, occ, risk in rows:
                rec = dict.fromkeys(CSV_COLUMNS, "0")
                rec.update(method=m, run=str(r), detectable=str(det), occluded=str(occ), collision_risk=str(risk))
                fh.write(",".join(rec[c] for c in CSV_COLUMNS) + "\n")

    base = [("croa", 0, 0, 1, 0), ("croa", 0, 1, 0, 1), ("croa", 1, 0, 1, 0), ("croa", 1, 0, 1, 0), ("pf", 0, 0, 1, 0)]
    other = [("croa", 0, 1, 0, 0), ("croa", 0, 1, 0, 0), ("croa", 1, 0, 1, 0), ("croa", 1, 0, 1, 0), ("rda", 0, 0, 1, 0)]
    frames(tmp_path / "a.csv", base)
    frames(tmp_path / "b.csv", other)
    assert per_run_summary.summarise(str(tmp_path / "a.csv"), str(tmp_path / "a.per_run.csv")) == 3
    per_run_summary.summarise(str(tmp_path / "b.csv"), str(tmp_path / "b.per_run.csv"))
    a = paired_runs.load(str(tmp_path / "a.per_run.csv"))
    assert a[("croa", 0)] == {"frames": 2, "detectable": 1, "occluded": 1, "collision_risk": 1}
    (rec,) = paired_runs.compare(a, paired_runs.load(str(tmp_path / "b.per_run.csv")), resamples=200)
    assert rec["method"] == "croa" and rec["runs"] == 2 and rec["identical_runs"] == 1
    # run 0: 0.5 → 0.0, run 1: 1.0 → 1.0
    assert rec["occlusion_base"] == pytest.approx(0.75) and rec["occlusion_other"] == pytest.approx(0.5)
    assert rec["difference"] == pytest.approx(-0.25)
    assert rec["ci95"][0] == pytest.approx(-0.5) and rec["ci95"][1] == pytest.approx(0.0)
    assert (rec["detectable_base"], rec["detectable_other"]) == (1, 2)
    # two pairs whose run numbers repeat (other seeds): pooled over all four runs, not merged by run number
    pooled = paired_runs.compare(*paired_runs.pool([(a, paired_runs.load(str(tmp_path / "b.per_run.csv")))] * 2),
                                 resamples=200)
    assert pooled[0]["runs"] == 4 and pooled[0]["difference"] == pytest.approx(-0.25)
    assert pooled[0]["detectable_other"] == 4


def test_table1_sensitivity_aggregates_draws_by_hand():
    """benchmarks/table1_sensitivity.py: spread and ordering counts of three synthetic results.json payloads."""
    from benchmarks import table1_sensitivity as ts

    def draw(croa_occ, rda_occ, croa_fr, rda_fr, excl, ap=None):
        fig = lambda occ, fr, a: dict(detectable_frames=fr, occlusion_ratio=occ, ap_r40_moderate=a,  # noqa: E731
                                      ap_r40_hard=a, stuck_runs=1, collisions=0)
        comp = {"occlusion_ratio": {"excludes_zero": excl}, "detectable_frames": {"excludes_zero": False}}
        return {"methods": {"croa": fig(croa_occ, croa_fr, ap), "rda": fig(rda_occ, rda_fr, 70.0)},
                "comparisons": {"rda_minus_croa": comp}}

    draws = [draw(0.6, 0.8, 700, 350, True, 50.0), draw(0.7, 0.65, 650, 360, False, 60.0),
             draw(0.62, 0.81, 800, 340, True, None)]
    agg = ts.aggregate(draws)
    assert agg["draws"] == 3
    occ = agg["methods"]["croa"]["occlusion_ratio"]
    assert (occ["min"], occ["median"], occ["max"]) == (0.6, 0.62, 0.7)
    ap = agg["methods"]["croa"]["ap_r40_moderate"]  # a missing AP (no detectable frame) is left out of the spread
    assert (ap["min"], ap["median"], ap["max"]) == (50.0, 55.0, 60.0) and ap["values"] == [50.0, 60.0, None]
    assert agg["orderings"]["rda"] == {"occlusion_lower": 2, "frames_higher": 3, "occlusion_ci_excludes_zero": 2,
                                       "frames_ci_excludes_zero": 0}
    text = ts.markdown(agg, [(0.0, 0.0, 0.0)] * 3)
    assert "| croa | 700 [650, 800] | 62.0 % [60.0 %, 70.0 %]" in text and "lower occlusion in 2/3" in text
    assert ts.parse_offsets("0,0,0; 1e-5,0,0;") == [(0.0, 0.0, 0.0), (1e-5, 0.0, 0.0)]
    for bad in ("1,2", "a,b,c", ";", "inf,0,0"):
        with pytest.raises(ValueError):
            ts.parse_offsets(bad)
    with pytest.raises(ValueError, match="no draws"):
        ts.aggregate([])


def test_table1_sensitivity_resumes_from_existing_draws(tmp_path, capsys):
    """main() reuses the draws whose results.json exists (no evaluation run) and refuses a draw written
    with another start offset."""
    import json

    from benchmarks import table1_sensitivity as ts

    fig = dict(detectable_frames=10, occlusion_ratio=0.5, ap_r40_moderate=None, ap_r40_hard=None, stuck_runs=0,
               collisions=0)
    for k, off in enumerate(((0.0, 0.0, 0.0), (1e-5, 0.0, 0.0))):
        (tmp_path / f"draw_{k}").mkdir()
        payload = {"methods": {"croa": fig}, "comparisons": {}, "config": {"start_offset": list(off)}, "machine": "m",
                   "runs": 20, "seed": 0}
        (tmp_path / f"draw_{k}" / "results.json").write_text(json.dumps(payload))
    assert ts.main(["--out", str(tmp_path), "--offsets", "0,0,0;1e-5,0,0"]) == 0
    rec = json.loads((tmp_path / "sensitivity.json").read_text())
    assert rec["draws"] == 2 and rec["methods"]["croa"]["detectable_frames"]["values"] == [10, 10]
    assert "| croa | 10 [10, 10]" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="another start offset"):
        ts.main(["--out", str(tmp_path), "--offsets", "0,0,0;2e-5,0,0"])
    with pytest.raises(SystemExit, match="runs / seed"):
        ts.main(["--out", str(tmp_path), "--offsets", "0,0,0", "--runs", "5"])


def test_ell_builds_match_brute_force():
    """The compressed-form builds of ``admm_qp`` (rank scatter) and of ``profile_ell_build`` (count
    gather, top_k) against a NumPy loop: each row's first k non-zeros in column order, zero-padded
    (rows with fewer, none, or more than k non-zeros); top_k holds the same entries where a row has ≤ k."""
    import chex
    import jax

    from benchmarks import profile_ell_build as peb

    rng = np.random.default_rng(5)
    k = 4
    X = (rng.normal(size=(12, 9)) * (rng.random((12, 9)) < 0.35)).astype(np.float32)
    X[0] = 0.0  # an empty row
    X[1] = rng.normal(size=9)  # a row with more than k non-zeros
    ref_vals, ref_cols = np.zeros((12, k), np.float32), np.zeros((12, k), np.int32)
    for i, row in enumerate(X):
        cols = np.flatnonzero(row)[:k]
        ref_cols[i, : cols.size], ref_vals[i, : cols.size] = cols, row[cols]
    out = {}
    for name, build in peb.BUILDS.items():
        vals, cols = jax.jit(build, static_argnums=1)(X, k)
        chex.assert_shape((vals, cols), (12, k))
        out[name] = (np.asarray(vals), np.asarray(cols))
    for name in ("rank_scatter", "count_gather"):
        np.testing.assert_array_equal(out[name][0], ref_vals, err_msg=name)
        np.testing.assert_array_equal(out[name][1], ref_cols, err_msg=name)
    short = (X != 0).sum(axis=1) <= k
    assert short[1] == False and short.sum() >= 8  # noqa: E712
    assert peb.same_sets(tuple(a[short] for a in out["topk"]), (ref_vals[short], ref_cols[short]))
    assert not peb.same_sets(tuple(a[~short] for a in out["topk"]), (ref_vals[~short], ref_cols[~short]))


def _tf32_by_hand(a):
    """Round float32 values to TF32 (10 mantissa bits, to nearest even), by integer arithmetic on the bits."""
    bits = np.asarray(a, np.float32).view(np.uint32).astype(np.uint64)
    lsb = (bits >> 13) & 1
    return (((bits + 0xFFF + lsb) >> 13) << 13).astype(np.uint32).view(np.float32)


def test_tf32_emulation_rounds_only_default_precision_products():
    """``emulate_tf32_refactor.tf32_default_products``: inside it, a jitted float32 product at the default
    precision equals the float64 product of the operands rounded to TF32 by hand; one at HIGHEST, and
    every product compiled after it, equals the unrounded one (float32 accumulation tolerance)."""
    import chex
    import jax
    import jax.numpy as jnp

    from benchmarks import emulate_tf32_refactor as emu

    rng = np.random.default_rng(7)
    a, b = (rng.normal(size=s).astype(np.float32) for s in ((5, 7), (7, 3)))
    exact = a.astype(np.float64) @ b.astype(np.float64)
    rounded = _tf32_by_hand(a).astype(np.float64) @ _tf32_by_hand(b).astype(np.float64)
    assert np.abs(rounded - exact).max() > 1e-4  # TF32 is visibly coarser than float32 here

    def products(x, y):
        return x @ y, jnp.matmul(x, y, precision=jax.lax.Precision.HIGHEST)

    with emu.tf32_default_products():
        default, highest = jax.jit(products)(a, b)
    chex.assert_shape((default, highest), (5, 3))
    np.testing.assert_allclose(default, rounded, rtol=0, atol=1e-5)
    np.testing.assert_allclose(highest, exact, rtol=0, atol=1e-5)
    after, _ = jax.jit(lambda x, y: products(x, y))(a, b)  # compiled after the context: the CPU's own lowering
    np.testing.assert_allclose(after, exact, rtol=0, atol=1e-5)


def _bash_functions(script: str, sed_range: str, body: str, env=None) -> str:
    """Run ``body`` in bash after defining the functions of ``benchmarks/<script>`` in ``sed_range`` (a
    ``sed -n`` address range); returns stdout."""
    import os
    import shutil
    import subprocess

    if shutil.which("bash") is None:
        pytest.skip("no bash")
    src = f"source <(sed -n '{sed_range}p' {ROOT / 'benchmarks' / script})\n"
    out = subprocess.run(["bash", "-c", src + body], capture_output=True, text=True, check=True,
                         env={**os.environ, **(env or {})})
    return out.stdout


def test_device_checkout_entries_split_into_folder_environment_and_name():
    """``device_eval_checkouts.sh``: an entry ``dir[+VAR=value...]`` gives the folder, the env(1)
    assignments and the run's name (root for ".", the variables' JAX_ prefix dropped, lower-cased)."""
    body = ('for e in . ctl ".+JAX_DEFAULT_MATMUL_PRECISION=highest" "old/ctl+A=1+B=x"; do split_entry "$e"; '
            'echo "$dir|$envs|$base"; done')
    lines = _bash_functions("device_eval_checkouts.sh", "/^split_entry()/,/^}/", body).splitlines()
    assert lines == [".||root", "ctl||ctl",
                     ".|JAX_DEFAULT_MATMUL_PRECISION=highest|root_default_matmul_precision-highest",
                     "old/ctl|A=1 B=x|ctl_a-1_b-x"]


def test_device_stash_and_bundle_keep_every_file(tmp_path):
    """``device_setup.sh``: ``stash`` moves files into ``all.tar`` at once (missing ones skipped),
    ``bundle_out`` adds the rest but ``log.txt`` and compresses it; nothing is lost on the way."""
    import tarfile

    out = tmp_path / "out"
    out.mkdir()
    for name in ("a.json", "b.csv", "log.txt"):
        (out / name).write_text(name)
    # c.err is only written if stash left exactly all.tar, b.csv and log.txt
    body = ('stash a.json missing.txt && [ "$(ls "$OUT" | tr "\\n" " ")" = "all.tar b.csv log.txt " ] '
            '&& echo c > "$OUT/c.err"; bundle_out')
    _bash_functions("device_setup.sh", "/^stash()/,$", body, env={"OUT": str(out)})
    assert sorted(p.name for p in out.iterdir()) == ["all.tar.gz", "log.txt"]
    with tarfile.open(out / "all.tar.gz") as tar:
        assert sorted(tar.getnames()) == ["a.json", "b.csv", "c.err"]
        assert tar.extractfile("a.json").read() == b"a.json"
