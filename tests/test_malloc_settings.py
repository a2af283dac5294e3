"""The malloc settings reach every training process: lerobot-train children and the ``limt`` process itself."""

import os
import subprocess
import sys
from importlib.metadata import entry_points

import pytest

from limt_lerobot.runs.phases import MALLOC_SETTINGS, offline_env, with_malloc_settings

pytestmark = pytest.mark.skipif(
    "GLIBC_TUNABLES" not in with_malloc_settings({}), reason="glibc tunables only"
)


def test_children_get_the_settings_unless_the_user_set_glibc_tunables(monkeypatch):
    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    assert offline_env()["GLIBC_TUNABLES"] == MALLOC_SETTINGS
    monkeypatch.setenv("GLIBC_TUNABLES", "")
    assert offline_env()["GLIBC_TUNABLES"] == ""


def _run_console(tmp_path, env_tunables):
    """``limt_lerobot.console.main`` as the console script ``show_env.py``: returns what the process that
    runs the script sees."""
    script = tmp_path / "show_env.py"
    script.write_text(
        "import os, sys\n"
        "print('restarted', repr(os.environ.get('GLIBC_TUNABLES')), sys.argv[1:])\n"
        "sys.exit(0)\n"
    )
    code = (
        "import sys\n"
        f"sys.argv = [{str(script)!r}, 'experiment', '--seeds=2']\n"
        "from limt_lerobot import console\n"
        "sys.exit(console.main())\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    if env_tunables is not None:
        env["GLIBC_TUNABLES"] = env_tunables
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)


def test_the_limt_script_restarts_once_with_the_settings_and_its_arguments(tmp_path):
    p = _run_console(tmp_path, None)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == f"restarted {MALLOC_SETTINGS!r} ['experiment', '--seeds=2']"


def test_the_limt_script_keeps_a_users_glibc_tunables_and_does_not_restart(tmp_path):
    p = _run_console(tmp_path, "")
    # no restart: limt's own main ran the arguments (an experiment without --config is refused)
    assert "restarted" not in p.stdout
    assert p.returncode != 0 and "--config" in (p.stdout + p.stderr)


def test_the_installed_limt_script_is_the_restarting_entry_point():
    (ep,) = [e for e in entry_points(group="console_scripts") if e.name == "limt"]
    assert ep.value == "limt_lerobot.console:main"
