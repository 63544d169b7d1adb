"""Bad input is refused before any work: one line naming what was wrong, a non-zero exit code,
no traceback, and nothing left behind (no file, no directory, no process).

Every case is a row of :data:`CASES`, run as a user would run it: the real ``ii`` command in a
fresh working directory holding only a regular file ``afile`` and a file ``magic.mcap`` with
nothing but the MCAP magic; ``{busy}`` in a row is a TCP port a listener of this test holds,
``{repo}`` the repository.
The ``ii mission`` rows run the default runtime (router, edge and ground processes), so they
also show that a usage error starts none of them.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
MCAP_MAGIC = b"\x89MCAP0\r\n"

# (argv after `ii`, the one line expected on stderr (a regular expression matched from its
# start), exit code)
CASES: list[tuple[list[str], str, int]] = [
    # output paths, checked before the first reading
    (["mission", "--summary", "."], r"ii mission: --summary: \. is a directory", 2),
    (["mission", "--summary", "/sys/s.json"], r"ii mission: --summary: cannot write in /sys",
     2),
    (["mission", "--summary", "afile/s.json"], r"ii mission: --summary: .*afile is a file", 2),
    (["mission", "--plot", "afile"], r"ii mission: --plot: afile is a file, not a directory",
     2),
    (["mission", "--plot", "/sys/figs"], r"ii mission: --plot: cannot write in /sys", 2),
    (["mission", "--log", "afile"], r"ii mission: --log: afile exists; choose another path", 2),
    (["mission", "--log-dir", "afile"], r"ii mission: --log-dir: afile is a file", 2),
    (["mission", "--foxglove", "--foxglove-port", "{busy}"],
     r"ii mission: --foxglove-port: cannot listen on 127\.0\.0\.1:\d+: Address already in use",
     2),
    (["mission", "--foxglove", "--foxglove-host", "no.such.host.invalid"],
     r"ii mission: --foxglove-host: cannot resolve 'no\.such\.host\.invalid'", 2),
    # option values
    (["mission", "--plot-steps", "a,b"],
     r"ii mission: --plot-steps: expected readings counts N,N,\.\.\., got 'a,b'", 2),
    (["mission", "--plot-steps", "99", "--max-measurements", "20"],
     r"ii mission: --plot-steps: 99 is beyond --max-measurements 20", 2),
    (["mission", "--plot-steps", "-3"], r"ii mission: --plot-steps: -3 is not a readings count",
     2),
    (["mission", "--sensor-from", "no.json"],
     r"ii mission: --sensor-from no\.json: No such file or directory$", 2),
    (["mission", "--sensor-from", "afile"],
     r"ii mission: --sensor-from afile: not a JSON summary \(Expecting value: line 1", 2),
    (["mission", "--sensor-from", "magic.mcap"],
     r"ii mission: --sensor-from magic\.mcap: not a JSON summary \(not UTF-8 text\)$", 2),
    (["mission", "--sensor-from", "."], r"ii mission: --sensor-from \.: Is a directory$", 2),
    (["ground", "--sensor-from", "no.json"],
     r"ii ground: --sensor-from no\.json: No such file or directory$", 2),
    (["mission", "--seed", "-1"], r"ii mission: --seed must be >= 0, got -1$", 2),
    (["mission", "--seed", "x"], r"ii mission: argument --seed: invalid int value: 'x'", 2),
    (["mission", "--noise", "0"], r"ii mission: --noise must be > 0 \(reading units\), got 0$",
     2),
    (["mission", "--tolerance", "nan"], r"ii mission: --tolerance must be > 0 cm, got nan$", 2),
    (["mission", "--max-measurements", "-1"], r"ii mission: --max-measurements must be >= 0",
     2),
    (["mission", "--n-live", "5"], r"ii mission: --n-live must be >= 10, got 5$", 2),
    (["mission", "--confirm-margin", "0.5"], r"ii mission: --confirm-margin must be >= 1", 2),
    (["mission", "--decide-models", "-1"], r"ii mission: --decide-models must be >= 0 nats", 2),
    (["mission", "--foxglove-port", "70000"],
     r"ii mission: --foxglove-port must be a TCP port, 0 \.\. 65535, got 70000$", 2),
    (["mission", "--foxglove-wait", "-2"], r"ii mission: --foxglove-wait must be >= 0 s", 2),
    (["mission", "--levels", "1,1"], r"ii mission: --levels: reading on white and on black "
     r"must differ", 2),
    (["mission", "--levels", "1,nan"],
     r"ii mission: argument --levels: expected DW,DB \(reading on white, on black\), got "
     r"'1,nan' \(see `ii mission --help`\)$", 2),
    (["mission", "--model", "triangle"], r"ii mission: argument --model: invalid choice", 2),
    # scenes the prior cannot hold
    (["mission", "--scene", "circle:100,100,4"],
     r"ii mission: --scene: x0 = 100 cm is outside the circle prior \(x0 in 0 \.\. 20 cm, "
     r"the field\)", 2),
    (["mission", "--scene", "circle:10,15,40"],
     r"ii mission: --scene: r = 40 cm is outside the circle prior \(r in 1 \.\. 15 cm\)", 2),
    (["mission", "--scene", "square:9,14,14,20", "--model", "square"],
     r"ii mission: --scene: half = 14 cm is outside the square prior", 2),
    (["mission", "--scene", "foo:1"],
     r"ii mission: argument --scene: expected circle:X0,Y0,R or square:X0,Y0,HALF,ANGLE_DEG "
     r"\(cm, degrees\), got 'foo:1' \(see `ii mission --help`\)$", 2),
    # ii ground
    (["ground", "--inproc"], r"ii ground: unrecognized arguments: --inproc", 2),
    (["ground", "--edge-wait", "-1"], r"ii ground: --edge-wait must be >= 0 s, got -1$", 2),
    (["ground", "--retry", "0"], r"ii ground: --retry must be > 0 s, got 0$", 2),
    (["ground", "--edge-sessions", "0"],
     r"ii ground: --edge-sessions must be within \[1, 8\], got 0$", 2),
    (["ground", "--plan-tail", "33", "--edge-lag", "1"],
     r"ii ground: --plan-tail must be 0 to 32 readings, got 33$", 2),
    (["ground", "--plan-depth", "4", "--plan-tail", "8"],
     r"ii ground: --plan-tail needs --edge-lag N \(the mission told readings as they come\)", 2),
    (["mission", "--plan-depth", "4", "--plan-tail", "8"],
     r"ii mission: --plan-tail: the ground ii mission starts is told a plan's walk once it "
     r"leaves the plan", 2),
    (["ground", "--plan-policy", "65", "--edge-lag", "1"],
     r"ii ground: --plan-policy must be 0 to 64 readings, got 65$", 2),
    (["ground", "--plan-depth", "4", "--plan-policy", "8"],
     r"ii ground: --plan-policy needs --edge-lag N \(the mission told readings as they "
     r"come\)", 2),
    (["ground", "--plan-depth", "4", "--edge-lag", "1", "--plan-policy", "8", "--plan-tail",
      "8"], r"ii ground: --plan-tail and --plan-policy both read below a plan's tree", 2),
    (["mission", "--plan-depth", "4", "--plan-policy", "8"],
     r"ii mission: --plan-policy: the ground ii mission starts is told a plan's walk once it "
     r"leaves the plan", 2),
    (["mission", "--inproc", "--plan-depth", "4", "--plan-policy", "8", "--calibrate"],
     r"ii mission: mission: plan_policy needs a point sensor with known levels and noise", 2),
    (["bench", "link", "--plan-policy", "-1"],
     r"ii bench link: --plan-policy: must be within \[0, 64\] readings, got -1$", 2),
    (["bench", "link", "--plan-policy", "4", "--plan-tail", "4"],
     r"ii bench link: --plan-policy and --plan-tail both read below a plan's tree", 2),
    (["bench", "bound", "--family", "prior"],
     r"ii bench bound: --family must be one of footprint, calibrate \(a sensor with a "
     r"footprint\), got 'prior'$", 2),
    (["bench", "bound", "--grid", "0"], r"ii bench bound: --grid must be 0\.05 to 2 cm, got 0\.0$",
     2),
    (["bench", "link", "--congestion", "nosuch"],
     r"ii bench link: --congestion: 'nosuch' is not auto, host or a TCP congestion control "
     r"this kernel has \(", 2),
    (["bench", "link", "--plan-tail", "-1"],
     r"ii bench link: --plan-tail: must be within \[0, 32\] readings, got -1$", 2),
    (["ground", "--pool", "--stall", "0"], r"ii ground --pool: --stall must be > 0 s, got 0$",
     2),
    (["ground", "--mission-id", "a b"], r"ii ground: --mission-id: 'a b' is not an id", 2),
    (["ground", "--stats", "."], r"ii ground: --stats: \. is a directory", 2),
    (["ground", "--log", "afile"],
     r"ii ground: --log: afile exists; choose another path \(--resume continues", 2),
    (["ground", "--mode", "peer", "--instrument", "nosuch", "--edge-wait", "1", "--no-log"],
     r"ii ground: nosuch: no edge of instrument 'nosuch' appeared within 1 s \(--edge-wait\)",
     1),
    # the fleet's one-shot commands: a bounded wait for a router (default 5 s), naming it
    (["missions", "--connect", "tcp/127.0.0.1:{busy}"],
     r"ii missions: cannot open the zenoh session: no Zenoh router answered at "
     r"tcp/127\.0\.0\.1:\d+ within 5 s \(--connect-timeout S waits longer\)$", 1),
    (["submit", "--instrument", "sim", "--connect", "tcp/127.0.0.1:{busy}",
      "--connect-timeout", "1"],
     r"ii submit: cannot open the zenoh session: no Zenoh router answered at "
     r"tcp/127\.0\.0\.1:\d+ within 1 s", 1),
    (["bench", "fleet", "--replay-cost", "-1"],
     r"ii bench fleet: --replay-cost must be within 1\.\.200, --n-live and --tolerance > 0$", 2),
    # the router, the edge and the logs
    (["router", "--listen", "tcp/127.0.0.1:{busy}"],
     r"ii router: cannot open the zenoh router: .*Address already in use \(os error 98\)$", 1),
    (["edge", "--listen", "tcp/127.0.0.1:{busy}"],
     r"ii edge: --listen: cannot open the zenoh session: .*Address already in use "
     r"\(os error 98\)$", 1),
    (["edge", "--heartbeat", "0"], r"ii edge: --heartbeat must be > 0 s, got 0.0$", 2),
    (["edge", "--sessions", "0"], r"ii edge: --sessions must be within \[1, 8\], got 0$", 2),
    (["edge", "--sessions", "2", "--listen", "tcp/127.0.0.1:{busy}"],
     r"ii edge: --sessions: several sessions cannot all listen on --listen's endpoints; "
     r"connect them to a router \(--connect\)$", 2),
    (["bench", "link", "--edge-sessions", "9"],
     r"ii bench link: --edge-sessions: must be within \[1, 8\], got 9$", 2),
    (["bench", "link", "--seeds", "1,x"],
     r"ii bench link: --seeds: expected integers or ranges like 1,2,5-8, got '1,x'$", 2),
    (["bench", "link", "--seeds", "1,2,1-3"],
     r"ii bench link: --seeds: a seed is given twice in '1,2,1-3'$", 2),
    (["bench", "link", "--seed", "3", "--seeds", "1,2"],
     r"ii bench link: --seed and --seeds: give one of them$", 2),
    (["router", "--config", "{repo}/deploy/zenoh/router.json5"],
     r"ii router: config: .*deploy/zenoh/router\.json5 is a template \(placeholders @CONNECT@, "
     r".*@LISTEN@.*@TLS_DIR@, @UNICAST@\); render it first with deploy/render_config\.py", 2),
    (["edge", "--config", "{repo}/deploy/zenoh/edge.json5", "--journal", "e.journal"],
     r"ii edge: config: .*edge\.json5 is a template .* deploy/render_config\.py", 2),
    (["log", "info", "magic.mcap"],
     r"ii log info: magic\.mcap: not a mission log \(8 bytes, 0 messages", 2),
    (["log", "info", "missing.mcap"], r"ii log info: .*missing\.mcap", 2),
    (["log", "export", "missing.mcap", "out.mcap"],
     r"ii log export: SOURCE: missing\.mcap: no such file$", 2),
    (["log", "export", "magic.mcap", "afile"],
     r"ii log export: TARGET: afile exists; choose another path$", 2),
    (["log", "export", "magic.mcap", "/sys/out.mcap"],
     r"ii log export: TARGET: cannot write in /sys", 2),
    (["bogus"], r"ii: argument COMMAND: invalid choice: 'bogus'", 2),
]


@pytest.fixture(scope="module")
def busy_port() -> Iterator[int]:
    """A TCP port held by a listener of this test."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield int(s.getsockname()[1])


def _tree(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): (p.stat().st_size if p.is_file() else -1)
            for p in sorted(root.rglob("*"))}


def _procs_with(marker: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if marker.encode() in (d / "environ").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                continue
    return pids


def _env(marker: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"]
                                     if env.get("PYTHONPATH") else "")
    env["II_TEST_MARK"] = marker
    env.pop("RUST_LOG", None)
    return env


@pytest.mark.parametrize(("argv", "expected", "code"), CASES,
                         ids=[" ".join(c[0]) for c in CASES])
def test_bad_input_is_one_line_naming_it_with_nothing_left_behind(
        argv: list[str], expected: str, code: int, busy_port: int, tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("a regular file\n")
    (tmp_path / "magic.mcap").write_bytes(MCAP_MAGIC)
    before = _tree(tmp_path)
    marker = uuid.uuid4().hex
    argv = [a.replace("{busy}", str(busy_port)).replace("{repo}", str(REPO)) for a in argv]
    p = subprocess.run([sys.executable, "-m", "ground", *argv], cwd=tmp_path, env=_env(marker),
                       capture_output=True, text=True, timeout=120)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    assert re.match(expected, lines[0]), lines[0]
    assert "Traceback" not in p.stderr and ".rs:" not in p.stderr
    assert p.returncode == code, p.stderr
    assert p.stdout == ""
    assert _tree(tmp_path) == before
    assert not _procs_with(f"II_TEST_MARK={marker}"), "processes left behind"


def test_a_reader_that_goes_away_ends_the_output_quietly(tmp_path: Path) -> None:
    """``ii log info --json | head`` and ``ii link status --json | head``: the pipe closes
    before (or while) ``ii`` writes; no BrokenPipeError traceback."""
    from ground.logs.missionlog import MissionLogWriter
    from ground.mission.config import MissionConfig

    log = tmp_path / "m.mcap"
    with MissionLogWriter(log, fsync=False) as w:
        w.on_start(MissionConfig(mission_id="abc123").to_dict())
    for argv in (["log", "info", "--json", str(log)], ["link", "status", "--json"]):
        r, wfd = os.pipe()
        os.close(r)  # the reader is gone before the first byte
        p = subprocess.run([sys.executable, "-m", "ground", *argv], stdout=wfd,
                           stderr=subprocess.PIPE, text=True, env=_env("pipe"), timeout=60)
        os.close(wfd)
        assert "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr
        assert p.returncode == 128 + signal.SIGPIPE, p.stderr
