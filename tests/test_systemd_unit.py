"""Tests of systemd/kdlabel.service: what it runs, how it is supervised, that systemd accepts it.

The daemon's side of the unit (READY, RELOADING, STOPPING, watchdog pings)
is tested in test_service.py and test_sdnotify.py; here the unit file
itself: its command line parses with kdlabel's own parser and uses the
paths the README installs to, and ``systemd-analyze verify`` (when this
machine has it) finds nothing wrong with it.
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from kdlabel.daemon.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "kdlabel.service"


def _unit() -> dict[str, dict[str, list[str]]]:
    """Sections -> key -> values (a key may repeat, as systemd allows)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for line in UNIT.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = out.setdefault(line.strip("[]"), {})
            continue
        key, _, value = line.partition("=")
        assert section is not None, f"{UNIT}: {line!r} before any section"
        section.setdefault(key.strip(), []).append(value.strip())
    return out


def test_unit_is_notify_with_watchdog_restart_and_hardening():
    s = _unit()["Service"]
    assert s["Type"] == ["notify"] and s["NotifyAccess"] == ["main"]
    assert float(s["WatchdogSec"][0]) > 0
    assert s["Restart"] == ["on-failure"]
    assert s["RestartPreventExitStatus"] == ["2"]  # kdlabel's exit status for bad config
    assert s["ExecReload"][0].endswith("kill -HUP $MAINPID")
    for key in ("NoNewPrivileges", "ProtectSystem", "ProtectHome", "PrivateTmp",
                "DynamicUser", "RestrictAddressFamilies", "SystemCallFilter"):
        assert key in s, key
    assert _unit()["Install"]["WantedBy"] == ["multi-user.target"]


def test_exec_start_parses_with_the_daemon_command_line():
    s = _unit()["Service"]
    argv = shlex.split(s["ExecStart"][0])
    assert argv[0].endswith("/bin/kdlabel") and argv[1] == "daemon"
    args = build_parser(argv[1:]).parse_args(argv[1:])
    assert args.config == "/etc/kdlabel/daemon.toml"
    # the state directory systemd creates for it (StateDirectory=kdlabel)
    assert args.state_dir == "/var/lib/" + s["StateDirectory"][0]
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    venv = argv[0].rsplit("/bin/", 1)[0]
    assert f"python3 -m venv {venv}" in readme and "/etc/kdlabel/daemon.toml" in readme
    assert "systemd/kdlabel.service" in readme


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze is not installed on this machine")
def test_systemd_accepts_the_unit(tmp_path):
    # The unit as installed, with ExecStart pointing at an executable that exists here
    # (verify checks that it does) and the same arguments.
    text = UNIT.read_text(encoding="utf-8")
    exec_start = shlex.split(_unit()["Service"]["ExecStart"][0])
    here = [sys.executable, "-m", "kdlabel.daemon.cli"] + exec_start[1:]
    unit = tmp_path / "kdlabel.service"
    unit.write_text(text.replace(_unit()["Service"]["ExecStart"][0], shlex.join(here)))
    done = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True,
                          text=True, timeout=60)
    complaints = [line for line in (done.stdout + done.stderr).splitlines()
                  if "kdlabel.service" in line]
    assert done.returncode == 0 and not complaints, done.stdout + done.stderr
