"""The systemd units of deploy/systemd: own users, secrets as credentials, hardening scores.

``systemd-analyze security --offline=true`` rates each unit's exposure (0 = locked down, 10 =
exposed); the goals of issue 16 are at most 3.0 for the router and the ground and 4.5 for the
edge (they were 6.7, 6.7 and 7.6).  The edge is a template, one instance per instrument, rated as
``ii-edge@lab1.service``.  Each service runs as its own user and gets its secrets through
``LoadCredential=`` -- exactly the files its rendered Zenoh config names under
``/run/credentials/UNIT`` -- so no service can read another's key or password, and no password
is in any config file or command line.  Skipped with a reason where systemd-analyze is missing.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
UNITS = REPO / "deploy" / "systemd"
RENDER = REPO / "deploy" / "render_config.py"
GOALS = {"ii-router.service": 3.0, "ii-ground.service": 3.0, "ii-ground@1.service": 3.0,
         "ii-edge@lab1.service": 4.5}
HARDENING = ("SystemCallFilter", "RestrictNamespaces", "ProtectKernelLogs", "ProtectClock",
             "ProtectHostname", "ProtectProc", "RestrictSUIDSGID", "RestrictRealtime",
             "PrivateMounts", "CapabilityBoundingSet", "NoNewPrivileges", "ProtectSystem")


def _settings(unit: str) -> dict[str, list[str]]:
    """``name -> values`` of the [Service] section of ``unit`` (instance ``%i`` = lab1)."""
    path = UNITS / (unit.split("@")[0] + "@.service" if "@" in unit else unit)
    out: dict[str, list[str]] = {}
    section = ""
    for line in path.read_text().splitlines():
        line = line.strip()
        if line.startswith("["):
            section = line
        elif section == "[Service]" and "=" in line and not line.startswith("#"):
            name, value = line.split("=", 1)
            out.setdefault(name, []).append(value.replace("%i", "lab1"))
    return out


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="needs systemd-analyze (systemd) to rate the units")
@pytest.mark.parametrize("unit", sorted(GOALS))
def test_unit_exposure_is_within_the_goal(unit: str) -> None:
    done = subprocess.run(["systemd-analyze", "security", "--offline=true", "--no-pager", unit],
                          cwd=UNITS, capture_output=True, text=True, timeout=60)
    found = re.search(rf"Overall exposure level for {re.escape(unit)}: ([0-9.]+)", done.stdout)
    assert found, done.stdout[-2000:] + done.stderr[-2000:]
    score = float(found.group(1))
    print(f"{unit}: exposure {score} (goal <= {GOALS[unit]})")
    assert score <= GOALS[unit], done.stdout


@pytest.mark.parametrize("unit", sorted(GOALS))
def test_unit_runs_as_its_own_user_with_the_hardening_and_no_password(unit: str) -> None:
    s = _settings(unit)
    for name in HARDENING:
        assert name in s, f"{unit}: no {name}="
    assert s["CapabilityBoundingSet"] == [""]  # empty: no capability at all
    assert s["ProtectProc"] == ["invisible"]
    users = {u: _settings(u)["User"] for u in GOALS}
    # one user per role: a ground's (ii-ground and its pool workers ii-ground@N), the router's,
    # the edges'
    roles = {u.split("@")[0].removesuffix(".service") for u in GOALS}
    assert len({tuple(v) for v in users.values()}) == len(roles), users
    assert s["User"][0].startswith("ii-") and s["User"][0] != "root"
    exec_start = " ".join(s["ExecStart"])
    # a password only as a file in the unit's credentials directory (%d), never as a value
    assert "password" not in re.sub(r"--password-file %d/\S+\.password", "", exec_start)
    if unit.startswith("ii-edge"):
        assert s["DeviceAllow"] == ["/dev/nxt rw"] and s["DevicePolicy"] == ["closed"]
    else:
        assert s["PrivateDevices"] == ["yes"]


@pytest.mark.parametrize(("unit", "role", "extra"), [
    ("ii-router.service", "router", ["--instrument", "lab1"]),
    ("ii-ground.service", "ground", ["--connect", "tls/localhost:7447"]),
    ("ii-ground@1.service", "ground", ["--connect", "tls/localhost:7447"]),
    ("ii-edge@lab1.service", "edge", ["--instrument", "lab1", "--connect", "tls/g:7447"]),
])
def test_unit_credentials_are_what_its_rendered_config_names(unit: str, role: str,
                                                            extra: list[str]) -> None:
    """Render the role's config for the unit's credentials directory: every file it names
    there is a LoadCredential= of the unit, read from the root-only tls directory."""
    creds = f"/run/credentials/{unit}"
    done = subprocess.run([sys.executable, str(RENDER), role, "--tls-dir", creds, *extra],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    code = "\n".join(ln for ln in done.stdout.splitlines() if not ln.lstrip().startswith("//"))
    named = set(re.findall(re.escape(creds) + r"/([A-Za-z0-9_.@-]+)", code))
    loaded = {v.split(":", 1)[0]: v.split(":", 1)[1] for v in _settings(unit)["LoadCredential"]}
    password = {n for n in loaded if n.endswith(".password")}
    assert named == set(loaded) - password, (named, loaded)
    assert all(p.startswith("/etc/intelligent-instrument/tls/") for p in loaded.values())
    if role != "router":  # the router's own password only when it meshes (ii-router-mesh.conf)
        assert len(password) == 1 and f"%d/{password.pop()}" in " ".join(
            _settings(unit)["ExecStart"])


@pytest.mark.parametrize("role", ["router", "ground", "edge"])
def test_a_config_rendered_for_a_long_link_scales_zenoh_s_timeouts_with_its_delay(
        role: str, tmp_path: Path) -> None:
    """``render_config.py --one-way-delay S`` (a satellite hop) puts the handshake timeouts,
    the lease and a blocked send's wait of :func:`protocol.session.long_link_transport` in the
    config, which Zenoh reads back; without it the config keeps Zenoh's defaults."""
    import json

    import zenoh

    where = {"router": ["--instrument", "lab1"],
             "ground": ["--connect", "tls/g.example.org:7447"],
             "edge": ["--instrument", "lab1", "--connect", "tls/g.example.org:7447"]}[role]
    got = {}
    for delay in ("0", "5"):
        out = tmp_path / f"{role}-{delay}.json5"
        done = subprocess.run([sys.executable, str(RENDER), role, *where, "--one-way-delay",
                               delay, "-o", str(out)], capture_output=True, text=True,
                              timeout=60)
        assert done.returncode == 0, done.stderr
        cfg = zenoh.Config.from_file(str(out))
        got[delay] = (json.loads(cfg.get_json("transport/link/tx/lease")),
                      json.loads(cfg.get_json(
                          "transport/link/tx/queue/congestion_control/block"))["wait_before_close"],
                      json.loads(cfg.get_json("transport/unicast/open_timeout")))
    assert got["5"] == (30_000, 25_000_000, 50_000)
    assert got["0"] == (10_000, 5_000_000, 10_000)  # Zenoh's own defaults
    bad = subprocess.run([sys.executable, str(RENDER), role, *where, "--one-way-delay", "nan"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.strip().startswith(
        "render_config.py: --one-way-delay: must be within [0, 3600) s"), bad.stderr
