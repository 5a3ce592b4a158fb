"""The console script and the documented commands."""

import os
import pathlib
import re
import subprocess
import sys

import pytest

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


def test_configure_xla_sets_eigen_and_host_device_count():
    env = {}
    cli.configure_xla(["evaluate", "--host-devices", "3"], env)
    assert env["XLA_FLAGS"].split() == ["--xla_cpu_multi_thread_eigen=false", "--xla_force_host_platform_device_count=3"]
    env = {cli.HOST_DEVICES_ENV: "5"}
    cli.configure_xla(["evaluate"], env)
    assert env["XLA_FLAGS"].endswith("--xla_force_host_platform_device_count=5")
    env = {}
    cli.configure_xla(["evaluate"], env)  # default: the usable cores
    assert env["XLA_FLAGS"].endswith(f"--xla_force_host_platform_device_count={cli.default_host_devices()}")
    # the user's XLA_FLAGS are kept; a device count already there wins
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
    cli.configure_xla(["evaluate", "--host-devices", "2"], env)
    assert env["XLA_FLAGS"] == "--xla_dump_to=/tmp/x --xla_force_host_platform_device_count=2"
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=8"}
    cli.configure_xla(["evaluate", "--host-devices", "2"], env)
    assert env["XLA_FLAGS"] == "--xla_force_host_platform_device_count=8"


@pytest.mark.parametrize("value", ["0", "-1", "two"])
def test_bad_host_devices_exit_code_2(value, capsys):
    assert cli.main(["evaluate", "--host-devices", value]) == 2
    assert "positive integer" in capsys.readouterr().err
    with pytest.raises(ValueError, match="positive integer"):
        cli.configure_xla(["evaluate"], {cli.HOST_DEVICES_ENV: value})


def test_host_devices_reach_jax_in_a_fresh_process():
    code = ("import sys; from croa_jax import cli; cli.configure_xla(sys.argv[1:]); import jax; "
            "print(jax.device_count('cpu'))")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run([sys.executable, "-c", code, "evaluate", "--host-devices", "3"], capture_output=True,
                          text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "3"
