"""Third-party viewers and readers on what we serve and write: the ``@foxglove/ws-protocol``
client on a live ``ii mission`` view; ``@mcap/core`` and foxglove's Rust ``mcap`` crate on a
mission log and its ``ii log export`` copy; foxglove's Go ``mcap`` CLI (``mcap doctor``,
``mcap cat --json``) on the copy.

Every message is decoded against the schema its channel advertises, as a viewer does:
protobuf with the channel's FileDescriptorSet (protobufjs), JSON with its JSON Schema (ajv,
draft 2020-12).  The npm packages are installed at test time into a temporary directory
(nothing is committed), the Rust reader (``tests/viewers/mcap_rs``) is built with cargo into a
temporary directory; the tests skip, saying why, when npm, cargo or their registries (or, for
the Go CLI, the Go module proxy) cannot be reached.  The scripts are in ``tests/viewers/``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from runtimeutil import Proc, processes

from ground import records

II = [sys.executable, "-m", "ground"]
VIEWERS = Path(__file__).resolve().parent / "viewers"
NPM_PACKAGES = ["@foxglove/ws-protocol@0.8", "ws@8", "protobufjs@8", "ajv@8", "@mcap/core@2",
                "@mcap/support@1"]
"""What the scripts need (major versions pinned)."""


@pytest.fixture(scope="module")
def node_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """The environment in which ``node tests/viewers/*.cjs`` finds the npm packages."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node and npm are needed for the third-party viewer tests")
    where = tmp_path_factory.mktemp("npm")
    (where / "package.json").write_text('{"private": true}\n')
    try:
        p = subprocess.run(["npm", "install", "--no-audit", "--no-fund", "--silent",
                            "--prefix", str(where), *NPM_PACKAGES],
                           capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired:
        pytest.skip("npm install of the viewer packages took over 300 s (registry unreachable?)")
    if p.returncode != 0:
        pytest.skip(f"npm install of {' '.join(NPM_PACKAGES)} failed (registry unreachable?): "
                    f"{(p.stderr.strip().splitlines() or ['?'])[-1]}")
    return {**os.environ, "NODE_PATH": str(where / "node_modules")}


def _node(script: str, *args: str, env: dict[str, str], timeout: float = 120) -> dict:
    p = subprocess.run(["node", str(VIEWERS / script), *args], capture_output=True, text=True,
                       env=env, timeout=timeout)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


@pytest.mark.slow
def test_foxglove_ws_protocol_clients_decode_every_advertised_channel_early_and_late(
        node_env: dict[str, str]) -> None:
    """A client that connects at once and one that connects after the third reading both get
    a message on every advertised channel, each decoding against its advertised schema, and
    the late one gets the latched field and true shape at once."""
    with processes() as procs:
        mission = Proc("ii mission", [
            *II, "mission", "--inproc", "--seed", "2", "--max-measurements", "6", "--n-live",
            "60", "--quiet", "--no-log", "--foxglove-port", "0", "--foxglove-wait", "60",
            "--foxglove-linger", "3"])
        procs.append(mission)
        url = re.search(r"ws://\S+", mission.wait_for(r"ws://127\.0\.0\.1:\d+",
                                                      stream="err")).group(0)
        seen = _node("live_client.cjs", url, "3", "120", env=node_env, timeout=180)
        assert mission.wait(60) == 0, mission.tail()
    assert seen["oldSubprotocol"] == "HTTP 400"  # foxglove.websocket.v1 alone is refused
    first, late = seen["first"], seen["late"]
    assert late is not None and late["startedAfterReadings"] == 3
    expected = {records.TOPIC_FIELD, records.TOPIC_TRUTH, records.TOPIC_HYPOTHESES,
                records.TOPIC_READINGS, records.TOPIC_NEXT, records.TOPIC_ENTROPY,
                records.TOPIC_ARM, records.TOPIC_PLOT_POSTERIOR, records.TOPIC_PLOT_READING}
    for client in (first, late):
        assert client["serverInfo"] and client["errors"] == [] and client["closed"]
        assert set(client["channels"]) == expected  # --inproc readings carry no joints
        for topic, ch in client["channels"].items():
            assert ch["messages"] >= 1, (client["name"], topic)
            assert ch["decoded"] == ch["messages"], (client["name"], topic, ch["firstError"])
            assert ch["schemaEncoding"] == ("jsonschema" if topic.startswith("/plot/")
                                            else "protobuf")
    assert first["channels"][records.TOPIC_PLOT_READING]["messages"] == 6
    for topic in (records.TOPIC_FIELD, records.TOPIC_TRUTH):  # latched: at once, not never
        assert late["channels"][topic]["firstAtMs"] < 2000, topic


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A real 5-reading ``ii mission`` log (router, edge and ground processes) and its
    ``ii log export`` copy."""
    where = tmp_path_factory.mktemp("viewer-logs")
    log, copy = where / "m.mcap", where / "m.json.mcap"
    p = subprocess.run([*II, "mission", "--seed", "3", "--max-measurements", "5", "--n-live",
                        "60", "--confirm-n-live", "0", "--quiet", "--log", str(log)],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    p = subprocess.run([*II, "log", "export", str(log), str(copy)], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return log, copy


@pytest.mark.slow
def test_mcap_core_decodes_every_channel_of_the_export_and_not_the_msgpack_ones(
        node_env: dict[str, str], logs: tuple[Path, Path]) -> None:
    log, copy = logs
    original = _node("read_mcap.cjs", str(log), env=node_env)["topics"]
    exported = _node("read_mcap.cjs", str(copy), env=node_env)["topics"]
    assert set(original) == set(exported)
    msgpack = {t for t, c in original.items() if c["encoding"] == "msgpack"}
    assert msgpack and all(original[t]["decoded"] == 0 for t in msgpack)  # why export exists
    for topic, ch in exported.items():
        assert ch["messages"] == original[topic]["messages"] >= 1, topic
        assert ch["decoded"] == ch["messages"], (topic, ch["firstError"])
        if topic in msgpack:
            assert (ch["encoding"], ch["schemaEncoding"]) == ("json", "jsonschema"), topic


@pytest.fixture(scope="module")
def go_mcap(tmp_path_factory: pytest.TempPathFactory) -> str:
    """foxglove's Go ``mcap`` CLI, installed with ``go install`` into a temporary GOBIN."""
    if shutil.which("go") is None:
        pytest.skip("go is needed to install foxglove's mcap CLI")
    where = tmp_path_factory.mktemp("go")
    env = {**os.environ, "GOBIN": str(where / "bin"), "GOPATH": str(where / "gopath"),
           "GOFLAGS": "-modcacherw"}
    try:
        p = subprocess.run(["go", "install", "github.com/foxglove/mcap/go/cli/mcap@latest"],
                           capture_output=True, text=True, env=env, timeout=500)
    except subprocess.TimeoutExpired:
        pytest.skip("go install of foxglove's mcap CLI took over 500 s")
    if p.returncode != 0:
        last = (p.stderr.strip().splitlines() or ["?"])
        pytest.skip("go install github.com/foxglove/mcap/go/cli/mcap@latest failed: "
                    + " ".join(ln.strip() for ln in last[-2:]))
    return str(where / "bin" / "mcap")


@pytest.mark.slow
def test_the_go_mcap_cli_reads_every_channel_of_the_export_as_json(
        go_mcap: str, logs: tuple[Path, Path]) -> None:
    _log, copy = logs
    doctor = subprocess.run([go_mcap, "doctor", str(copy)], capture_output=True, text=True,
                            timeout=120)
    assert doctor.returncode == 0, doctor.stdout + doctor.stderr
    cat = subprocess.run([go_mcap, "cat", "--json", str(copy)], capture_output=True, text=True,
                         timeout=120)
    assert cat.returncode == 0, cat.stderr
    topics: dict[str, int] = {}
    for line in cat.stdout.splitlines():
        row = json.loads(line)
        assert isinstance(row["message"], dict), row["topic"]
        topics[row["topic"]] = topics.get(row["topic"], 0) + 1
    assert records.TOPIC_STEP in topics and any(t.startswith("/protocol/") for t in topics)


@pytest.fixture(scope="module")
def mcap_rs(tmp_path_factory: pytest.TempPathFactory) -> str:
    """``tests/viewers/mcap_rs``: a reader on foxglove's Rust ``mcap`` crate, built with cargo
    into a temporary target directory (minutes: it compiles zstd and lz4)."""
    if os.environ.get("II_TEST_RUST_MCAP") != "1":
        pytest.skip("the Rust mcap reader compiles zstd and lz4 (85 s of the suite's wall time, "
                    "2.5 min of CPU, measured): set II_TEST_RUST_MCAP=1 to run it")
    if shutil.which("cargo") is None:
        pytest.skip("cargo is needed to build the Rust mcap reader")
    target = tmp_path_factory.mktemp("cargo-target")
    try:
        p = subprocess.run(["cargo", "build", "--release", "--quiet", "--locked"],
                           cwd=VIEWERS / "mcap_rs", capture_output=True, text=True,
                           env={**os.environ, "CARGO_TARGET_DIR": str(target)}, timeout=900)
    except subprocess.TimeoutExpired:
        pytest.skip("cargo build of the Rust mcap reader took over 900 s")
    if p.returncode != 0:
        pytest.skip("cargo build of tests/viewers/mcap_rs failed (crates.io unreachable?): "
                    + " ".join((p.stderr.strip().splitlines() or ["?"])[-2:]))
    return str(target / "release" / "mcap-rs-check")


@pytest.mark.slow
def test_the_rust_mcap_crate_reads_every_json_channel_of_the_export(
        mcap_rs: str, logs: tuple[Path, Path]) -> None:
    log, copy = logs
    runs = [subprocess.run([mcap_rs, str(path)], capture_output=True, text=True, timeout=120)
            for path in (log, copy)]
    for r in runs:
        assert r.returncode == 0, r.stderr
    original, exported = (json.loads(r.stdout)["topics"] for r in runs)
    assert set(original) == set(exported)
    msgpack = {t for t, c in original.items() if c["encoding"] == "msgpack"}
    assert {t.split("/")[1] for t in msgpack} == {"mission", "protocol"}
    for topic in msgpack:
        ch = exported[topic]
        assert (ch["encoding"], ch["schemaEncoding"]) == ("json", "jsonschema"), topic
        assert ch["parsed"] == ch["messages"] == original[topic]["messages"] >= 1, topic
