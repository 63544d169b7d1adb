"""What the command lines offer is what they do: ``--version``, ``ii ground --help`` without
``--inproc`` or a prior-drawn scene, ``ii edge``'s documented default scene, and the errors of
``ii mission``'s ground process said as ``ii mission``'s.  No process is started here."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from edge.__main__ import build_parser as edge_parser
from ground.cli import build_parser
from ground.cli import mission as cli_mission
from ground.cli import runtime as cli_runtime
from ground.remote import launcher
from protocol.cli import version, zenoh_options
from protocol.session import config_from_options


def _help(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args([*argv, "--help"])
    assert e.value.code == 0
    return " ".join(capsys.readouterr().out.split())


def test_ii_and_ii_edge_say_their_version(capsys: pytest.CaptureFixture[str]) -> None:
    for parser in (build_parser(), edge_parser()):
        with pytest.raises(SystemExit) as e:
            parser.parse_args(["--version"])
        assert e.value.code == 0
        out = capsys.readouterr().out.strip()
        assert out.endswith(f"(intelligent-instrument) {version()}") and out.startswith("ii")
    assert version() != "unknown"


def test_ii_ground_help_offers_neither_inproc_nor_a_prior_drawn_scene(
        capsys: pytest.CaptureFixture[str]) -> None:
    ground = _help(["ground"], capsys)
    assert "--inproc" not in ground
    assert "drawn from the" not in ground and "default: unknown, as for a real arm" in ground
    assert "ends with an error naming the instrument (default 30;" in ground
    mission = _help(["mission"], capsys)
    assert "--inproc" in mission and "drawn from the --model prior" in mission


def test_ii_edge_documents_why_its_default_scene_is_fixed(
        capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        edge_parser().parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "default circle:12,17,4, a fixed scene: the edge knows no prior" in text


def test_the_ground_of_ii_mission_names_ii_mission_in_its_errors(tmp_path: Path) -> None:
    args = build_parser().parse_args(["mission", "--seed", "3"])
    config = cli_mission.make_config(args, cli_mission.make_scene(args))
    path = launcher.write_mission_config(config, tmp_path / "m.json")
    argv = launcher.ground_argv(path, cli_mission.output_config(args), instrument="sim")
    child = build_parser().parse_args(argv[3:])
    assert cli_runtime.runtime_config(child).prog == "ii mission"
    alone = build_parser().parse_args(["ground"])
    assert cli_runtime.runtime_config(alone).prog == "ii ground"


def test_zenoh_config_names_the_config_file_unless_config_does(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """As zenohd and the Zenoh examples do; the processes of ``ii mission`` do not inherit it."""
    env_file = tmp_path / "env.json5"
    env_file.write_text('{mode: "peer", connect: {endpoints: ["tcp/127.0.0.1:7999"]}}\n')
    given = tmp_path / "given.json5"
    given.write_text('{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:7998"]}}\n')
    args = build_parser().parse_args(["router"])
    env = {"ZENOH_CONFIG": str(env_file)}
    z = zenoh_options(args, env)
    assert z.config_file == str(env_file) and z.mode is None  # the file's mode, not "router"
    assert config_from_options(z).get_json("connect/endpoints") == '["tcp/127.0.0.1:7999"]'
    z = zenoh_options(build_parser().parse_args(["router", "--config", str(given)]), env)
    assert z.config_file == str(given)
    assert zenoh_options(args, {}).config_file is None
    assert zenoh_options(args, {}).mode == "router"
    assert zenoh_options(args, {"ZENOH_CONFIG": ""}).config_file is None
    monkeypatch.setenv("ZENOH_CONFIG", str(env_file))
    assert zenoh_options(args).config_file == str(env_file)  # os.environ by default
    assert "ZENOH_CONFIG" not in launcher.child_env()


def _readme_mission_options() -> list[str]:
    """Every ``--option`` in the first column of the README's ``ii mission`` option table."""
    text = (Path(__file__).resolve().parent.parent / "README.md").read_text(encoding="utf-8")
    section = text.split("## What `ii mission` does", 1)[1].split("\n## ", 1)[0]
    rows = [ln for ln in section.splitlines() if ln.startswith("| `")]
    assert len(rows) > 10, "README's ii mission option table is missing"
    return sorted({o for row in rows for o in re.findall(r"--[a-z][a-z-]*", row.split(" | ")[0])})


def test_every_option_in_the_readme_table_is_an_option_of_ii_mission(
        capsys: pytest.CaptureFixture[str]) -> None:
    mission = _help(["mission"], capsys)
    named = _readme_mission_options()
    top = _help([], capsys)  # the table's --version row is of `ii` itself
    missing = [o for o in named
               if not re.search(rf"{o}\b(?!-)", top if o == "--version" else mission)]
    assert not missing, missing
    for option in ("--quiet", "--log-dir", "--foxglove-host"):
        assert option in named, option


@pytest.mark.parametrize("argv", [["--foxglove-port", "0"], ["--foxglove-wait", "2"],
                                  ["--foxglove-linger", "1"], ["--foxglove-host", "::1"]])
def test_a_foxglove_option_given_without_foxglove_still_serves_the_live_view(
        argv: list[str]) -> None:
    given = cli_mission.output_config(build_parser().parse_args(["mission", *argv]))
    assert given.foxglove
    plain = cli_mission.output_config(build_parser().parse_args(["mission"]))
    assert not plain.foxglove and (plain.foxglove_port, plain.foxglove_wait_s) == (8765, 0.0)


def test_every_ii_command_line_in_the_readme_parses(capsys: pytest.CaptureFixture[str]) -> None:
    """The README's examples (``ii ...`` lines, also after ``;``, ``&&``, ``|``, ``:::`` and
    ``--``) are accepted by the parsers as written."""
    text = (Path(__file__).resolve().parent.parent / "README.md").read_text(encoding="utf-8")
    seen = []
    for line in text.replace("\\\n", " ").splitlines():
        for seg in re.split(r";|&&|:::|\|| -- ", line.split(" #")[0]):
            m = re.match(r"^\s*(?:\$ )?(?:[A-Z_]+=\S+ )*ii (.*)$", seg.strip())
            if not m:
                continue
            argv = shlex.split(m.group(1))
            seen.append(argv)
            try:
                if argv[0] == "edge" and argv[1:2] != ["journal"]:
                    edge_parser().parse_args(argv[1:])
                else:
                    build_parser().parse_args(argv)
            except SystemExit as e:
                pytest.fail(f"README: `ii {m.group(1)}` is refused ({e.code}): "
                            f"{capsys.readouterr().err.strip()}")
    assert len(seen) >= 15 and ["log", "export", "FILE.mcap", "COPY.mcap"] in seen


@pytest.mark.parametrize("command", ["mission", "ground"])
def test_no_patches_leaves_the_ground_no_calibration_patch_to_read(
        command: str, capsys: pytest.CaptureFixture[str]) -> None:
    from ground.mission.loop import Mission

    assert "--no-patches" in _help([command], capsys)
    argv = [command, "--calibrate", "--n-live", "40", "--confirm-n-live", "0",
            "--max-measurements", "1", "--spacing", "4", "--search-spacing", "0"]
    default = cli_mission.make_config(build_parser().parse_args(argv))
    assert len(default.patches) == 2
    config = cli_mission.make_config(build_parser().parse_args([*argv, "--no-patches"]))
    assert config.patches == () and config.to_dict()["patches"] == []
    mission = Mission(config)
    point = mission.next_point()
    step = mission.step
    patch_points = {(p.x_cm, p.y_cm) for p in default.patches}
    assert not step.calibration and point not in patch_points
    assert not patch_points & set(zip(step.candidates_x.tolist(), step.candidates_y.tolist(),
                                      strict=True))


def test_a_drawn_scene_comes_from_the_prior_box_the_ground_is_given() -> None:
    from ground.mission.sources import prior_scene

    for seed in range(20):
        boxed = cli_mission.make_scene(build_parser().parse_args(
            ["mission", "--seed", str(seed), "--prior", "x0=-10:0,r=2:3"]))
        x0, y0, r = boxed.shape.params
        assert -10 <= x0 <= 0 and 0 <= y0 <= 30 and 2 <= r <= 3
        plain = cli_mission.make_scene(build_parser().parse_args(["mission", "--seed",
                                                                  str(seed)]))
        assert tuple(plain.shape.params) == tuple(prior_scene("circle", seed).shape.params)


def test_a_given_scene_is_checked_against_the_prior_box_the_ground_is_given() -> None:
    argv = ["mission", "--scene", "circle:-1,10,5"]
    with pytest.raises(ValueError, match="x0 = -1 cm is outside the circle prior"):
        cli_mission.make_scene(build_parser().parse_args(argv))
    scene = cli_mission.make_scene(build_parser().parse_args([*argv, "--prior", "x0=-10:20"]))
    assert tuple(scene.shape.params) == (-1.0, 10.0, 5.0)
    with pytest.raises(ValueError, match=r"x0 = -1 cm is outside the circle prior \(x0 in -0\.5"):
        cli_mission.make_scene(build_parser().parse_args([*argv, "--prior", "x0=-0.5:20"]))
