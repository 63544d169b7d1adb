"""``ii mission``'s launcher hands its ground process typed configs, not a rebuilt command line.

The command line is turned into a :class:`MissionConfig` and an :class:`OutputConfig` once; the
launcher writes the first as JSON for the ground child's ``--mission-config`` and passes the
second as ``ii ground`` options.  No process is started here.
"""

from __future__ import annotations

import ast
import dataclasses
import json
from pathlib import Path

import pytest

from ground.cli import build_parser
from ground.cli import mission as cli_mission
from ground.cli import runtime as cli_runtime
from ground.mission.config import MissionConfig
from ground.remote import launcher
from ground.science.inquiry import InquiryConfig
from ground.science.models import Field, Levels
from ground.views.outputs import OutputConfig

REPO = Path(__file__).resolve().parent.parent

MISSION_ARGS = [
    "--model", "square", "--scene", "square:9.25,14.5,4,25", "--seed", "7", "--noise", "0.2",
    "--levels", "0.9,0.05", "--tolerance", "0.3", "--max-measurements", "77", "--n-live", "150",
    "--confirm-n-live", "0", "--confirm-margin", "1.3", "--decide-models", "2.5",
    "--spacing", "1.5", "--search-spacing", "0", "--estimator", "histogram",
    "--criterion", "variance", "--scoring", "resampled",
]
OUTPUT_ARGS = [
    "--summary", "out/s.json", "--plot", "figs", "--plot-steps", "3,9", "--quiet",
    "--log", "m.mcap", "--log-dir", "logs", "--foxglove", "--foxglove-host", "0.0.0.0",
    "--foxglove-port", "0", "--foxglove-wait", "2.5", "--foxglove-linger", "1.5",
    "--strict", "--plot-combined",
]


def _mission_args(*extra: str):
    return build_parser().parse_args(["mission", *MISSION_ARGS, *extra])


def test_a_non_default_mission_config_survives_its_plain_and_json_forms() -> None:
    config = MissionConfig(
        model="square", levels=Levels(d_white=0.9, d_black=0.05, sigma=0.2),
        field=Field((0.0, 18.5), (1.0, 29.0)), tolerance_cm=0.3, tolerances={"angle": 2.0},
        max_measurements=77, seed=7, n_live=150, confirm_n_live=0, confirm_margin=1.3,
        decide_models=2.5, inquiry=InquiryConfig(spacing_cm=1.5, search_spacing_cm=None,
                                                 estimator="histogram", criterion="variance"),
        compare_models=("square",), evidence_every_step=True, mission_id="m-1",
        scene={"shape": "square", "params": {"x0": 9.25, "y0": 14.5, "half": 4.0,
                                             "angle": 25.0}},
    )
    assert config != MissionConfig()
    assert MissionConfig.from_dict(config.to_dict()) == config
    assert MissionConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert MissionConfig.from_dict(MissionConfig().to_dict()) == MissionConfig()


def test_from_dict_names_what_it_cannot_rebuild() -> None:
    d = MissionConfig().to_dict()
    with pytest.raises(ValueError, match="wingspan"):
        MissionConfig.from_dict({**d, "wingspan": 3})
    with pytest.raises(ValueError, match="workspace"):
        MissionConfig.from_dict({**d, "reachable": "arm"})
    with pytest.raises(ValueError, match="cost term"):
        MissionConfig.from_dict({**d, "inquiry": {**d["inquiry"],
                                                  "costs": [{"name": "fuel", "weight": 1}]}})


def test_the_launcher_hands_the_ground_the_mission_config_and_outputs(tmp_path: Path) -> None:
    """What ``ii mission`` decided is what its ground child runs: the MissionConfig read back
    from the ``--mission-config`` file equals the parent's, and so do the outputs."""
    args = _mission_args(*OUTPUT_ARGS)
    scene = cli_mission.make_scene(args)
    config = cli_mission.make_config(args, scene)
    outputs = cli_mission.output_config(args)
    assert config.scene == scene.describe() and config.seed == 7 and config.n_live == 150
    assert outputs == OutputConfig(
        summary=Path("out/s.json"), plot_dir=Path("figs"), plot_steps=(3, 9), progress=False,
        log_path=Path("m.mcap"), log_dir=Path("logs"), foxglove=True, foxglove_host="0.0.0.0",
        foxglove_port=0, foxglove_wait_s=2.5, foxglove_linger_s=1.5, strict=True,
        plot_combined=True)

    path = launcher.write_mission_config(config, tmp_path / "mission.json")
    argv = launcher.ground_argv(path, outputs, instrument="sim",
                                zenoh_opts=["--mode", "client", "--connect", "tcp/127.0.0.1:1"])
    assert argv[1:4] == ["-m", "ground", "ground"]
    child = build_parser().parse_args(argv[3:])
    assert child.func is cli_runtime.run
    assert cli_runtime.mission_config(child) == config
    assert cli_mission.output_config(child) == outputs
    assert cli_runtime.runtime_config(child).instruments == ("sim",)

    default = cli_mission.output_config(_mission_args())
    assert default == OutputConfig() and launcher.output_argv(default) == []


def test_the_edge_child_gets_the_scene_noise_levels_and_seed_exactly() -> None:
    args = _mission_args()
    config = cli_mission.make_config(args, cli_mission.make_scene(args))
    argv = launcher.edge_argv(config, instrument="sim", journal=Path("e.journal"))
    opts = dict(zip(argv[3::2], argv[4::2], strict=False))
    assert opts["--scene"] == "square:9.25,14.5,4.0,25.0"
    assert (opts["--seed"], opts["--noise"], opts["--levels"]) == ("7", "0.2", "0.9,0.05")


def test_a_drawn_scene_is_handed_over_with_exact_floats(tmp_path: Path) -> None:
    args = build_parser().parse_args(["mission", "--seed", "3"])
    scene = cli_mission.make_scene(args)
    config = cli_mission.make_config(args, scene)
    text = launcher.scene_arg(config.scene)
    assert [float(v) for v in text.split(":")[1].split(",")] == list(scene.shape.params)
    path = launcher.write_mission_config(config, tmp_path / "m.json")
    assert MissionConfig.from_dict(json.loads(path.read_text())).scene == scene.describe()


def test_the_launcher_refuses_a_config_its_ground_could_not_rebuild(tmp_path: Path) -> None:
    named = dataclasses.replace(MissionConfig(), reachable=lambda x, y: x > 1,
                                reachable_name="left of 1 cm")
    with pytest.raises(ValueError, match="workspace"):
        launcher.write_mission_config(named, tmp_path / "m.json")
    unnamed = dataclasses.replace(MissionConfig(), reachable=lambda x, y: x > 1)
    with pytest.raises(ValueError, match="does not survive"):
        launcher.write_mission_config(unnamed, tmp_path / "m.json")
    assert not (tmp_path / "m.json").exists()


def test_only_command_line_modules_import_argparse() -> None:
    """Libraries take typed configs: argparse is for ``ground/cli/``, ``protocol/cli.py`` and
    the ``main()`` entry points of ``python -m edge``, the link tools and the NXT emulator."""
    allowed = {"ground/__main__.py", "protocol/cli.py", "edge/__main__.py", "edge/journal_cli.py",
               "sim/link/cli.py", "sim/link/__main__.py", "sim/nxt/__main__.py"}
    offenders = []
    for pkg in ("ground", "protocol", "edge", "sim"):
        for path in sorted((REPO / pkg).rglob("*.py")):
            rel = path.relative_to(REPO).as_posix()
            if rel.startswith("ground/cli/") or rel in allowed:
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                if "argparse" in names or any(n.startswith("ground.cli") for n in names):
                    offenders.append(f"{rel}:{node.lineno}")
    assert offenders == []


def test_the_edge_child_gets_the_true_footprint_and_the_ground_its_beliefs(
        tmp_path: Path) -> None:
    """``--psf`` reaches the simulated edge; what the ground is told (``--assume-*``,
    ``--calibrate``, ``--prior``, the calibration patches) reaches the ground's config file."""
    args = _mission_args("--psf", "2.5", "--assume-psf", "0", "--assume-levels", "1,0",
                         "--prior", "x0=-5:25,half=0.5:13")
    config = cli_mission.make_config(args, cli_mission.make_scene(args))
    argv = launcher.edge_argv(config, instrument="sim", journal=Path("e.journal"))
    opts = dict(zip(argv[3::2], argv[4::2], strict=False))
    assert opts["--psf"] == "2.5" and opts["--levels"] == "0.9,0.05"
    back = MissionConfig.from_dict(json.loads(
        launcher.write_mission_config(config, tmp_path / "m.json").read_text()))
    s = back.sensor
    assert (s.psf_fwhm.value, s.d_white.value, s.d_black.value, s.sigma.value) == (0, 1, 0, 0.2)
    assert back.prior == {"x0": (-5.0, 25.0), "half": (0.5, 13.0)} and len(back.patches) == 2
    cal = cli_mission.make_sensor(_mission_args("--calibrate", "--assume-noise", "0.05"))
    assert set(cal.inferred) == {"d_white", "d_black", "psf_fwhm"} and cal.sigma.value == 0.05
    truth = cli_mission.make_sensor(_mission_args("--psf", "1.5"))
    assert truth.psf_fwhm.value == 1.5 and not truth.inferred


@pytest.mark.parametrize("argv, message", [
    (["--prior", "q=1:2"], "--prior: square has no parameter 'q'"),
    (["--prior", "half=0:3"], "--prior: half is a size"),
    (["--assume-noise", "0"], "--assume-noise must be > 0"),
    (["--assume-psf", "-1"], "--assume-psf must be >= 0"),
    (["--psf", "-0.5"], "--psf must be >= 0"),
    (["--assume-levels", "0.5,0.5"], "--assume-levels"),
])
def test_bad_sensor_and_prior_options_are_named(argv: list[str], message: str) -> None:
    args = _mission_args(*argv)
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        cli_mission.make_config(args, cli_mission.make_scene(args))


def test_a_malformed_prior_is_refused_by_the_parser_in_one_line(capsys) -> None:
    for bad in ("x0=3", "x0=a:b", "x0=3:1", "x0=1:2,x0=1:3"):
        with pytest.raises(SystemExit) as exc:
            build_parser().parse_args(["mission", "--prior", bad])
        assert exc.value.code == 2
        assert "--prior" in capsys.readouterr().err
