"""The fast scripts in ``examples/`` still run against the package and print sound figures.

Each runs in its own process (``qp_batch.py`` turns on float64 globally), with
small sizes. ``compare_planners.py`` and ``tune_from_poor_start.py`` compile the
closed loop and take minutes; the closed loop they drive is covered by
``test_rollout.py`` and ``test_tuning.py``.
"""

import pathlib
import re
import subprocess
import sys

import pytest

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


def _run(script, *args, cwd):
    proc = subprocess.run([sys.executable, str(EXAMPLES / script), *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, f"{script} failed:\n{proc.stdout}\n{proc.stderr[-3000:]}"
    return proc.stdout


def _number(pattern, text):
    match = re.search(pattern, text)
    assert match, f"{pattern!r} not in the output:\n{text}"
    return float(match.group(1))


def _assert_png(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, f"{path} is not a plotted PNG"


@pytest.mark.timeout(300)
def test_quickstart(tmp_path):
    out = _run("quickstart.py", "--batch", "8", "--num-samples", "200", "--out", "q.png", cwd=tmp_path)
    _assert_png(tmp_path / "q.png")
    # a viewpoint through the gap sees more of the target than the start pose behind the cars
    rows = {line.split("(")[0].strip(): [float(v) for v in line.split(")")[-1].split()]
            for line in out.splitlines() if re.match(r"^(start|left|lane|right)", line)}
    assert {"start", "left, gap view"} <= set(rows), out
    assert rows["left, gap view"][-1] < rows["start"][-1], out  # exact-box C_occ
    assert 0.0 <= _number(r"C_occ\(exact\) from the start pose mean ([0-9.]+)", out) <= 1.0


@pytest.mark.timeout(300)
def test_qp_batch(tmp_path):
    out = _run("qp_batch.py", "--batch", "8", cwd=tmp_path)
    assert "solved 8/8 QPs" in out, out
    assert _number(r"max relative x difference to OSQP: ([0-9.e+-]+)", out) < 1e-3
    implicit = _number(r"implicit (-?[0-9.e+-]+)", out)
    fd = _number(r"finite differences (-?[0-9.e+-]+)", out)
    assert abs(implicit - fd) <= 1e-4 * max(1.0, abs(fd)), out


@pytest.mark.timeout(300)
def test_lidar_scan(tmp_path):
    out = _run("lidar_scan.py", "--out", "l.png", cwd=tmp_path)
    _assert_png(tmp_path / "l.png")
    returns = _number(r"returns: (\d+)", out)
    assert 0 < returns <= _number(r"rays: (\d+)", out)
    assert _number(r"obstacle points: (\d+)", out) > 0


def test_compare_planners_table_pairs_each_estimate_with_its_ci():
    """``compare_planners.format_table`` (no closed loop: a summary of rollout.summarize's keys)."""
    sys.path.insert(0, str(EXAMPLES))
    try:
        import compare_planners
    finally:
        sys.path.remove(str(EXAMPLES))
    row = {"runs": 3, "occlusion_ratio": 0.61, "occlusion_ratio_ci": (0.58, 0.65), "occlusion_ratio_mean": 0.63,
           "occlusion_ratio_mean_ci": (0.59, 0.67), "collisions": 0, "stuck_runs": 1, "time_to_target": 9.48,
           "min_clearance": 0.754}
    table = compare_planners.format_table(
        {"croa": row, "pf": {**row, "time_to_target": None}},
        {"pf_minus_croa": {"mean": 0.355, "ci95": (0.315, 0.4)}})
    lines = table.splitlines()
    assert lines[2] == "| CROA | 0.610 [0.580, 0.650] | 0.630 [0.590, 0.670] | 0 | 1 | 9.5 s | 0.75 m |", table
    assert "| never reached |" in lines[3]
    assert lines[4] == "PF − CROA (per-run means, paired): +0.355 [+0.315, +0.400]", table
