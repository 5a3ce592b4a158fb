"""The console script and the documented commands."""

import pathlib
import re
import subprocess
import sys

from croa_jax import cli

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_help_lists_every_subcommand(capsys):
    try:
        cli.main(["--help"])
    except SystemExit as exit_:
        assert exit_.code == 0
    out = capsys.readouterr().out
    assert "croa-jax" in out
    for name in [*cli.SUBCOMMANDS, *cli.PASSTHROUGH]:
        assert name in out


def test_console_script_runs():
    proc = subprocess.run(
        [sys.executable, "-c", "import sys; from croa_jax.cli import main; sys.exit(main(['--version']))"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "croa_jax" in proc.stdout


def test_ci_runs_exactly_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)\n```", readme, flags=re.S)
    test_cmds = [b.strip() for b in blocks if "pytest" in b]
    assert test_cmds, "README has no test command"
    ci_lines = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert test_cmds[0] in ci_lines
