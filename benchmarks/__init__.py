"""croa_jax benchmark suite (issue 9).

One module per hot path (``bench_admm_qp``, ``bench_collision``, ``bench_lidar``,
``bench_detector``, ``bench_planner``, ``bench_tuning``, ``bench_evaluation``),
each a plain script whose ``main()`` prints JSON lines
``{name, machine, value, unit, reference, reference_value, ratio, goal, met}``;
:mod:`benchmarks.common` holds the shared machine label, timing helpers and the
entry / goal logic; ``python -m benchmarks`` (see :mod:`benchmarks.__main__`)
runs them all and writes the JSON report, the Markdown table and the
scaling-curve PNGs (:mod:`benchmarks.plotting`); :mod:`benchmarks.report`
builds ``benchmarks/REPORT.md`` from saved results.
"""
