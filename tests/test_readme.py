"""The README's API tour runs as written and computes what its comments say.

The block under "## API tour" is executed verbatim (one closed loop of 8 CROA runs, one lidar scan
and one detector pass compile here); the checks compare its results with independent references:
the QP's analytic optimum, the boxes' distance from their vertices, the simulate records' shapes.
"""

import argparse
import pathlib
import re

import chex
import jax
import numpy as np
import pytest

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def _tour_code() -> str:
    text = README.read_text()
    section = text[text.index("## API tour"):text.index("\n## ", text.index("## API tour") + 1)]
    blocks = re.findall(r"```python\n(.*?)\n```", section, flags=re.S)
    assert len(blocks) == 1, "the API tour should hold exactly one python block"
    return blocks[0]


@pytest.fixture(scope="module")
def tour():
    ns: dict = {}
    exec(compile(_tour_code(), str(README) + ":API tour", "exec"), ns)  # noqa: S102 - our own README
    return ns


@pytest.mark.timeout(600)
def test_api_tour_runs_and_its_results_hold(tour):
    cj = tour["cj"]
    # the QP: min ½|x|² + x0 − x1 on the box [0, 1]²  →  x = (0, 1), analytically
    sol = tour["sol"]
    assert int(sol.status) == cj.admm_qp.SOLVED
    np.testing.assert_allclose(np.asarray(sol.x), [0.0, 1.0], atol=1e-3)
    # the occlusion probability is a probability
    assert 0.0 <= float(tour["p_occ"]) <= 1.0
    # the box distance: separated boxes, distance no more than the closest vertex pair's
    d, scene = tour["d"], tour["scene"]
    va = np.asarray(cj.geometry.box_vertices(scene.obstacles[0]))
    vb = np.asarray(cj.geometry.box_vertices(scene.obstacles[1]))
    vertex_gap = np.min(np.linalg.norm(va[:, None] - vb[None], axis=-1))
    assert not bool(d.penetrating) and 0.0 < float(d.distance) <= vertex_gap + 1e-4
    # the closed loop over the 8 scenes
    records = tour["records"]
    chex.assert_shape(records.pose, (8, records.pose.shape[1], 3))
    chex.assert_shape(records.reached, (8,))
    m = cj.rollout.run_metrics(records)
    assert not m["collision"].any()
    # the scan and the detector's fixed-size output
    dets, config = tour["dets"], tour["model_config"]
    chex.assert_shape((dets.scores, dets.valid), (config.max_detections,))
    assert int(tour["cj"].target_point_count(tour["mj_scene"], tour["scan"])) == 0  # hidden, as the comment says
    assert int(dets.valid.sum()) >= 1  # the cars ahead of the ego are in view
    assert np.all(np.diff(np.asarray(dets.scores)[np.asarray(dets.valid)]) <= 1e-6)
    assert jax.tree_util.tree_leaves(tour["params"])


def _readme_commands():
    """Every ``croa-jax SUBCOMMAND ...`` the README shows (inline code and bash blocks, continuations joined)."""
    text = README.read_text().replace("\\\n", " ")
    blocks = re.findall(r"```[a-z]*\n(.*?)\n```", text, flags=re.S)
    prose = re.sub(r"```[a-z]*\n.*?\n```", "", text, flags=re.S)
    spans = [line for b in blocks for line in b.splitlines()]
    spans += [s.replace("\n", " ") for s in re.findall(r"`([^`]+)`", prose)]  # inline code may wrap
    cmds = []
    for span in spans:
        cmds += [m.group(1).strip() for m in re.finditer(r"croa-jax ([a-z][a-z-]*(?: [^|;&]*)?)", span)]
    return cmds


def _passthrough_flags(name, capsys):
    """The flags of a subcommand that parses its own arguments, read from its ``--help``."""
    import importlib

    from croa_jax import cli

    with pytest.raises(SystemExit):
        importlib.import_module(cli.PASSTHROUGH[name][0]).main(["--help"])
    return set(re.findall(r"(--[a-z][a-z0-9-]*)", capsys.readouterr().out))


def test_every_flag_the_readme_shows_exists(capsys):
    """A flag renamed or dropped in the CLI must not live on in the README."""
    from croa_jax import cli

    parser = cli.build_parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    cmds = _readme_commands()
    assert len(cmds) >= 10, cmds
    checked = 0
    for cmd in cmds:
        name, *rest = cmd.split()
        assert name in subparsers, f"README shows an unknown subcommand: croa-jax {cmd}"
        if name in cli.PASSTHROUGH:
            known = _passthrough_flags(name, capsys)
        else:
            known = subparsers[name]._option_string_actions
        for flag in re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", " ".join(rest)):
            assert flag in known, f"README: croa-jax {name} has no {flag} (in `croa-jax {cmd}`)"
            checked += 1
    assert checked >= 20


def test_every_file_the_readme_names_exists():
    """Paths into the repository (code spans, image links) and ``tests/X.py::test_y`` names in the README
    must exist: a moved record or a renamed test must take its README reference along."""
    root = README.parent
    text = README.read_text()
    paths = set(re.findall(r"(?<![\w/.~-])((?:croa_jax|docs|benchmarks|examples|tests|\.ci)/[\w./-]*\w)", text))
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert len(images) >= 5 and len(paths) >= 30, (images, len(paths))
    # a weights prefix (``--detector-weights croa_jax/weights/second_small_cpu``) names PREFIX.json / .msgpack
    missing = [p for p in sorted(paths | set(images)) if not (root / p).exists() and not (root / f"{p}.json").exists()]
    assert not missing, f"the README names files that do not exist: {missing}"
    for module, name in re.findall(r"(tests/\w+\.py)::(\w+)", text):
        assert re.search(rf"^def {name}\(", (root / module).read_text(), flags=re.M), f"{module}::{name}"


def test_every_script_flag_the_readme_shows_exists():
    """``examples/X.py --flag`` and ``benchmarks/X.py --flag`` in the README: the script must define the flag
    (read from its ``add_argument`` calls, so no script is run)."""
    root = README.parent
    text = README.read_text().replace("\\\n", " ")
    spans = re.findall(r"`([^`]+)`", re.sub(r"```[a-z]*\n(.*?)\n```", lambda m: f"`{m.group(1)}`", text, flags=re.S))
    checked = 0
    for span in spans:
        for script, args in re.findall(r"((?:examples|benchmarks)/\w+\.py)((?: +[^ `]+)*)", span.replace("\n", " ")):
            flags = re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", args)
            if not flags:
                continue
            source = (root / script).read_text()
            defined = set(re.findall(r"add_argument\(\s*\"(--[a-z][a-z0-9-]*)\"", source))
            for flag in flags:
                assert flag in defined, f"README: {script} has no {flag}"
                checked += 1
    assert checked >= 4, checked
