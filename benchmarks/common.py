"""Shared plumbing of the benchmark suite (issue 9): machine label, timing, entries, goals.

Every benchmark prints (and the runner collects) *entries*, one dict per
measurement with the keys of :data:`ENTRY_KEYS`::

    {name, machine, value, unit, reference, reference_value, ratio, goal, met}

* ``value`` / ``unit``: the measurement (``ms``, ``s``, ``rays/s``, ``x`` ...).
* ``reference`` / ``reference_value``: what it is compared with, measured in
  the same run (OSQP, cvxpy, the "mjx" backend ...) or, where a module says
  so, the goal's threshold.
* ``ratio``: how many times *better* than the reference — ``reference_value /
  value`` for times (a speed-up), ``value / reference_value`` for rates and
  dimensionless figures. ``> 1`` means ours is faster. See :func:`ratio_of`.
* ``goal``: the target as text starting with a comparison, e.g. ``"<= 10 ms"``
  or ``">= 1e5 QPs/s on an H100"``; ``met``: ``True`` / ``False``, or ``None``
  when the goal does not apply on this machine (a GPU goal on the CPU).

Timing conventions (:func:`time_call`): compile time (trace + lower +
compile, or the first call) is reported separately from run time; run time is
the median of several calls, each ended with ``jax.block_until_ready``.

Nothing here imports JAX at module import time, so the runner and the unit
tests stay light.
"""

from __future__ import annotations

import json
import math
import os
import platform
import re
import statistics
import time
from dataclasses import dataclass, field

ENTRY_KEYS = ("name", "machine", "value", "unit", "reference", "reference_value", "ratio", "goal", "met")

TIME_UNITS = {"ns": 1e-9, "us": 1e-6, "µs": 1e-6, "ms": 1e-3, "s": 1.0, "min": 60.0}


# --------------------------------------------------------------------------- machine label
def cpu_model(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (falls back to ``platform``), with its family where a
    virtual machine shows a bare vendor name (``"AMD EPYC (family 26)"``: family 25 is Zen 3 / 4, 26 Zen 5,
    hosts whose speeds differ by about 2×)."""
    fields = {}
    try:
        with open(cpuinfo) as f:
            for line in f:
                key, _, value = line.partition(":")
                fields.setdefault(key.strip().lower(), value.strip())
    except OSError:
        pass
    name = fields.get("model name")
    if not name:
        return platform.processor() or platform.machine()
    if not any(ch.isdigit() for ch in name) and fields.get("cpu family"):
        name += f" (family {fields['cpu family']})"
    return name


def cpu_cores() -> int:
    """CPU cores usable by this process (affinity mask, else ``os.cpu_count()``)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def machine_label(devices=None) -> str:
    """A clear machine label: the accelerator(s) from ``jax.devices()`` or the CPU model and cores.

    Examples: ``"CPU: Intel(R) Xeon(R) Processor, 2 cores (jax 0.10.2)"``,
    ``"GPU: 1x NVIDIA H100 80GB HBM3 (+16 CPU cores, jax 0.11.2)"``.
    """
    import jax

    devices = jax.devices() if devices is None else list(devices)
    cpu = f"{cpu_model()}, {cpu_cores()} cores"
    plat = devices[0].platform
    if plat == "cpu":
        extra = f", {len(devices)} XLA host devices" if len(devices) > 1 else ""
        return f"CPU: {cpu}{extra} (jax {jax.__version__})"
    kinds = sorted({d.device_kind for d in devices})
    return f"{plat.upper()}: {len(devices)}x {'/'.join(kinds)} (+{cpu_cores()} CPU cores, jax {jax.__version__})"


def machine_kind(label: str) -> str:
    """``"gpu"`` for a label of an accelerator machine, else ``"cpu"``."""
    return "cpu" if label.startswith("CPU") or label.startswith("cpu") else "gpu"


# --------------------------------------------------------------------------- timing
@dataclass
class Timing:
    """Result of :func:`time_call` (seconds)."""

    compile_s: float  # trace + lower + compile (or first call minus a run)
    median_s: float  # median over the timed calls
    min_s: float
    times_s: list = field(default_factory=list)

    @property
    def repeats(self) -> int:
        return len(self.times_s)


def block(x):
    """``jax.block_until_ready`` on any pytree (no-op for non-JAX values)."""
    import jax

    return jax.block_until_ready(x)


def closed_loop(step, batch, states, cfg, steps: int):
    """A batch's planner states and observations after ``steps`` closed-loop steps.

    Args:
        step: ``jit(vmap(planner.step))``; batch: the (B,) scenarios; states: their planner
        states; cfg: the ``PlannerConfig`` (``dt``, ``vehicle``); steps: how many steps.

    Returns:
        ``(states, observations)``: oracle observations at the poses reached, each scenario's
        first control applied through the kinematics at every step.
    """
    import jax

    from croa_jax import kinematics, planner

    observe = jax.jit(jax.vmap(planner.oracle_observation))
    move = jax.jit(jax.vmap(lambda p, u: kinematics.step(p, u, cfg.dt, cfg.vehicle)))
    pose = batch.ego
    for _ in range(steps):
        u, states, _ = step(states, observe(batch, pose))
        pose = move(pose, u)
    return states, observe(batch, pose)


def time_call(fn, *args, repeats: int = 5, min_time_s: float = 0.0, max_repeats: int = 1000,
              fresh_compile: bool = True) -> Timing:
    """Time ``fn(*args)``: compile separately, then the median of ``repeats`` blocked calls.

    If ``fn`` is a ``jax.jit`` function, it is lowered and compiled explicitly
    (``compile_s`` = trace + lower + compile) and the compiled executable is
    timed; otherwise the first call is the warm-up and ``compile_s`` is its
    time minus the median run. With ``min_time_s`` > 0, calls continue past
    ``repeats`` until that much time was spent timing (at most ``max_repeats``).
    With ``fresh_compile`` (default) JAX's in-memory caches are cleared first
    (``jax.clear_caches()``), so that ``compile_s`` is a real compilation even
    if the same function was compiled earlier in the process (a warm-up
    elsewhere would otherwise make it a cache hit of ~0 s).

    Args:
        fn: callable; a ``jax.jit``-wrapped function gets the explicit compile.
        *args: its arguments.
        repeats: timed calls (≥ 1).
        min_time_s: keep timing until this many seconds have passed.
        max_repeats: cap on timed calls.

    Returns:
        :class:`Timing`.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    target = fn
    if fresh_compile:
        import jax

        jax.clear_caches()
    t0 = time.perf_counter()
    compiled = None
    if hasattr(fn, "lower"):
        try:
            compiled = fn.lower(*args).compile()
        except Exception:  # noqa: BLE001 - static args etc.: fall back to a warm-up call
            compiled = None
    if compiled is not None:
        compile_s = time.perf_counter() - t0
        target = compiled
        block(target(*args))  # first run (allocations, autotuning) stays out of the numbers
    else:
        block(fn(*args))
        compile_s = time.perf_counter() - t0
    times = []
    start = time.perf_counter()
    while len(times) < repeats or (time.perf_counter() - start < min_time_s and len(times) < max_repeats):
        t = time.perf_counter()
        block(target(*args))
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    if compiled is None:
        compile_s = max(compile_s - med, 0.0)
    return Timing(compile_s=compile_s, median_s=med, min_s=min(times), times_s=times)


def parse_split_devices(ap, text: str, host_devices: int) -> list:
    """The sorted device counts of a ``--split-devices`` value (``"2,8"``; ``""`` → ``[]``), each checked to lie in
    [2, ``host_devices``]; a bad value ends the script through ``ap.error`` before any work."""
    try:
        counts = sorted({int(k) for k in text.split(",") if k.strip()})
    except ValueError:
        ap.error(f"--split-devices must be comma-separated integers, got {text!r}")
    if any(k < 2 or k > host_devices for k in counts):
        ap.error(f"--split-devices counts must lie in [2, --host-devices = {host_devices}], got {counts}")
    return counts


def time_calls_interleaved(fns: dict, *args, repeats: int = 5, fresh_compile: bool = True) -> dict:
    """Time several functions on the same arguments in interleaved rounds: ``{key: Timing}``.

    Each function is compiled (as in :func:`time_call`, JAX's in-memory caches cleared once first, and
    ``compile_s`` as there: trace + lower + compile, or the first call minus the median for a plain
    callable) and run once before any timing; then every round calls each function once, in turn. A
    drift of a shared host's speed then moves them alike, which back-to-back :func:`time_call` runs do
    not ensure.

    Args:
        fns: ``{key: callable}``; a ``jax.jit``-wrapped callable gets the explicit compile.
        *args: their common arguments.
        repeats: rounds (≥ 1).
        fresh_compile: clear JAX's in-memory caches first (as :func:`time_call`); False keeps the
            compilations of earlier calls (``compile_s`` is then a cache hit).

    Returns:
        ``{key: Timing}`` in the order of ``fns``.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    import jax

    if fresh_compile:
        jax.clear_caches()
    targets, compile_s, first_call = {}, {}, {}
    for key, fn in fns.items():
        t0 = time.perf_counter()
        target, first_call[key] = fn, True
        if hasattr(fn, "lower"):
            try:
                target, first_call[key] = fn.lower(*args).compile(), False
            except Exception:  # noqa: BLE001 - static args etc.: the first call compiles
                pass
        compile_s[key] = time.perf_counter() - t0
        block(target(*args))  # first run (allocations) stays out of the numbers
        if first_call[key]:
            compile_s[key] = time.perf_counter() - t0
        targets[key] = target
    times = {key: [] for key in fns}
    for _ in range(repeats):
        for key, target in targets.items():
            t = time.perf_counter()
            block(target(*args))
            times[key].append(time.perf_counter() - t)
    out = {}
    for key, ts in times.items():
        med = statistics.median(ts)
        c = max(compile_s[key] - med, 0.0) if first_call[key] else compile_s[key]
        out[key] = Timing(compile_s=c, median_s=med, min_s=min(ts), times_s=ts)
    return out


# --------------------------------------------------------------------------- goals
_GOAL_RE = re.compile(r"^\s*(<=|>=|≤|≥|<|>|=<|=>)\s*([-+]?[0-9][0-9,_]*\.?[0-9]*(?:[eE][-+]?[0-9]+)?)\s*(.*)$")
_OPS = {"<=": "<=", "=<": "<=", "≤": "<=", "<": "<", ">=": ">=", "=>": ">=", "≥": ">=", ">": ">"}


def parse_goal(goal):
    """``(op, threshold, rest)`` of a goal text such as ``"<= 10 ms"`` or ``"≥ 1,000 scans/s on an H100"``.

    Returns ``None`` when the text does not start with a comparison and a number.
    A time threshold is kept in the goal's own unit (the rest's first word).
    """
    if not isinstance(goal, str):
        return None
    m = _GOAL_RE.match(goal)
    if not m:
        return None
    op, num, rest = m.groups()
    try:
        threshold = float(num.replace(",", "").replace("_", ""))
    except ValueError:
        return None
    return _OPS[op], threshold, rest.strip()


def _convert(value: float, unit: str | None, goal_rest: str) -> float:
    """``value`` in the time unit the goal text names, if both are time units."""
    words = goal_rest.split()
    gunit = words[0] if words else None
    if unit in TIME_UNITS and gunit in TIME_UNITS and unit != gunit:
        return value * TIME_UNITS[unit] / TIME_UNITS[gunit]
    return value


def goal_met(value, goal, unit: str | None = None):
    """Whether ``value`` (in ``unit``) satisfies ``goal`` text; ``None`` if unparseable or no value."""
    parsed = parse_goal(goal)
    if parsed is None or value is None or not _finite(value):
        return None
    op, thr, rest = parsed
    v = _convert(float(value), unit, rest)
    return {"<=": v <= thr, "<": v < thr, ">=": v >= thr, ">": v > thr}[op]


def shortfall(value, goal, unit: str | None = None):
    """By what factor ``value`` misses ``goal`` (> 1 means missed, 1.0 met exactly, < 1 met with margin).

    For an upper bound (``<= T``) it is ``value / T`` (times too slow); for a
    lower bound (``>= T``) it is ``T / value`` (times too few). ``None`` when
    the goal cannot be parsed or the value is missing / not positive.
    """
    parsed = parse_goal(goal)
    if parsed is None or value is None or not _finite(value):
        return None
    op, thr, rest = parsed
    v = _convert(float(value), unit, rest)
    if op in ("<=", "<"):
        return v / thr if thr > 0 else None
    return thr / v if v > 0 else math.inf


def _finite(x) -> bool:
    try:
        return math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


# --------------------------------------------------------------------------- entries
def ratio_of(value, reference_value, unit: str | None):
    """Times better than the reference: ``ref / value`` for time units, else ``value / ref``."""
    if not _finite(value) or not _finite(reference_value) or float(value) == 0 or float(reference_value) == 0:
        return None
    value, reference_value = float(value), float(reference_value)
    return reference_value / value if unit in TIME_UNITS else value / reference_value


def make_entry(name, value, unit, reference=None, reference_value=None, goal=None, met=None, *,
               machine: str | None = None, **extra) -> dict:
    """One benchmark entry (see the module docstring); ``ratio`` is computed by :func:`ratio_of`.

    ``met`` left ``None`` with a parseable ``goal`` stays ``None`` (the caller
    decides whether a goal applies on this machine); pass ``met="auto"`` to
    evaluate the goal text on ``value``.
    """
    if met == "auto":
        met = goal_met(value, goal, unit)
    entry = {
        "name": str(name),
        "machine": machine if machine is not None else machine_label(),
        "value": _plain(value),
        "unit": unit,
        "reference": reference,
        "reference_value": _plain(reference_value),
        "ratio": ratio_of(value, reference_value, unit),
        "goal": goal,
        "met": None if met is None else bool(met),
    }
    entry.update({k: _plain(v) for k, v in extra.items()})
    return entry


def error_entry(name: str, error: str, machine: str, **extra) -> dict:
    """An entry for a benchmark that failed: ``value`` None, ``met`` None, ``error`` the message."""
    entry = dict.fromkeys(ENTRY_KEYS)
    entry.update(name=name, machine=machine, error=str(error))
    entry.update(extra)
    return entry


def normalize_entry(raw: dict, machine: str, module: str | None = None) -> dict:
    """A module's printed entry in the suite's form.

    Keeps every key the module printed; sets the suite's machine label (the
    module's own is kept as ``machine_module``), recomputes ``ratio`` with
    :func:`ratio_of` (one definition for the whole report), and adds
    ``shortfall`` for goals that are not met.

    Raises:
        ValueError: ``raw`` is not a dict with a ``name``.
    """
    if not isinstance(raw, dict) or "name" not in raw:
        raise ValueError(f"not a benchmark entry: {raw!r}")
    entry = dict.fromkeys(ENTRY_KEYS)
    entry.update(raw)
    if raw.get("machine") and raw.get("machine") != machine:
        entry["machine_module"] = raw["machine"]
    entry["machine"] = machine
    if module is not None:
        entry["module"] = module
    entry["ratio"] = ratio_of(entry["value"], entry["reference_value"], entry["unit"])
    if entry.get("met") is not None:
        entry["met"] = bool(entry["met"])
    if entry.get("met") is False:
        entry["shortfall"] = entry_shortfall(entry)
    return entry


def entry_shortfall(entry: dict):
    """:func:`shortfall` of an entry against its goal text, judged on the right quantity.

    * ``"ratio >= 1"`` — on ``ratio``;
    * ``">= 20x"`` on an entry whose unit is not ``x`` — a speed-up over the reference, on ``ratio``;
    * ``">= osqp"`` (a comparison with a name, not a number) — on ``ratio`` against 1;
    * otherwise on ``value`` (time units converted).
    """
    goal = entry.get("goal")
    if not isinstance(goal, str):
        return None
    g = goal.strip()
    if g.lower().startswith("ratio"):
        return shortfall(entry.get("ratio"), g[5:], None)
    parsed = parse_goal(g)
    if parsed is not None:
        op, thr, rest = parsed
        first = rest.split()[0] if rest.split() else ""
        if first in ("x", "×") and entry.get("unit") != "x":
            return shortfall(entry.get("ratio"), f"{op} {thr}", None)
        return shortfall(entry.get("value"), g, entry.get("unit"))
    m = re.match(r"^\s*(>=|≥|>)\s*[A-Za-z]", g)
    if m:
        return shortfall(entry.get("ratio"), ">= 1", None)
    return None


def _plain(x):
    """JSON-friendly scalars (NumPy / JAX scalars to Python floats/ints)."""
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    try:
        if hasattr(x, "item"):
            return x.item()
    except (TypeError, ValueError):
        pass
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    return str(x)


def emit(entry: dict, stream=None) -> dict:
    """Print an entry as one JSON line (flushed) and return it."""
    import sys

    print(json.dumps(entry, default=str), file=stream or sys.stdout, flush=True)
    return entry


def parse_lines(text: str) -> tuple[list, list]:
    """(entries, other JSON objects) from a module's stdout; non-JSON lines are skipped."""
    entries, infos = [], []
    for line in text.splitlines():
        line = line.strip()
        if not line.startswith("{"):
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(obj, dict) and "name" in obj and "value" in obj:
            entries.append(obj)
        elif isinstance(obj, dict):
            infos.append(obj)
    return entries, infos


# --------------------------------------------------------------------------- formatting
def fmt_value(x, digits: int = 3) -> str:
    """A compact number: ``1.23e+05``, ``12.3``, ``0.0456``; ``—`` for None."""
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if not isinstance(x, (int, float)):
        return str(x)
    if not math.isfinite(x):
        return str(x)
    ax = abs(x)
    if ax != 0 and (ax >= 1e5 or ax < 1e-3):
        return f"{x:.{digits - 1}e}"
    if ax >= 100:
        return f"{x:.0f}"
    return f"{x:.{digits}g}"


def met_mark(entry: dict) -> str:
    """``yes`` / ``NO (2.1x short)`` / ``n/a`` / ``ERROR`` for a table cell."""
    if entry.get("error"):
        return "ERROR"
    met = entry.get("met")
    if met is None:
        return "n/a" if entry.get("goal") else ""
    if met:
        return "yes"
    sf = entry.get("shortfall")
    return f"NO ({sf:.2f}x off)" if isinstance(sf, (int, float)) and math.isfinite(sf) else "NO"


def markdown_table(entries: list) -> str:
    """The REPORT.md table of entries (one row each, grouped by machine)."""
    head = "| benchmark | value | unit | reference | ref. value | ratio | goal | met |\n"
    head += "| --- | ---: | --- | --- | ---: | ---: | --- | --- |\n"
    out = []
    machines = []
    for e in entries:
        if e.get("machine") not in machines:
            machines.append(e.get("machine"))
    for m in machines:
        rows = []
        for e in entries:
            if e.get("machine") != m:
                continue
            name = str(e.get("name")).replace("|", "\\|")
            if e.get("error"):
                err = str(e["error"]).strip().splitlines()
                err = (err[-1] if err else "error")[:160].replace("|", "\\|")
                rows.append(f"| {name} | — | | error: {err} | | | {e.get('goal') or ''} | ERROR |")
                continue
            rows.append(
                "| {} | {} | {} | {} | {} | {} | {} | {} |".format(
                    name, fmt_value(e.get("value")), e.get("unit") or "",
                    str(e.get("reference") or "").replace("|", "\\|"), fmt_value(e.get("reference_value")),
                    fmt_value(e.get("ratio")) if e.get("ratio") is not None else "",
                    str(e.get("goal") or "").replace("|", "\\|"), met_mark(e),
                )
            )
        out.append(f"**Machine: {m}**\n\n" + head + "\n".join(rows) + "\n")
    return "\n".join(out)
