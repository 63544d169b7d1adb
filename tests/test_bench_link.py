"""``ii bench link`` over several seeds (``--seeds``): the pooled ratios and the option's parsing;
one real run over loopback (router, edge and ground processes, no root needed)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from runtimeutil import PYTHON, env

from ground.bench.link import LONG_LINK_CONGESTION, Row, pool_rows, profile_congestion
from ground.cli.bench import _seeds


def _row(profile: str, depth: int | str, seed: int, wall: float, base: float,
         readings: int = 10) -> Row:
    return Row(profile=profile, plan_depth=depth, transport="tcp", readings=readings,
               edge_readings=readings, wall_s=wall, compute_s=0.0, rtt_s=0.0, ideal_s=wall,
               ratio=1.0, outage_s=0.0, rt_per_reading=1.0, retries=0, duplicates=0,
               ping_s=None, lost_frames=0, latency_median_s=0.0, latency_max_s=0.0,
               loopback_wall_s=base, ratio_to_loopback=wall / base, seed=seed)


def test_pooled_link_ratios_are_the_walls_over_their_baselines_per_profile_and_depth() -> None:
    rows = [_row("loopback", 1, 1, 10.0, 10.0), _row("delay-250ms", "auto", 1, 12.0, 10.0, 11),
            _row("outage-10s", "auto", 1, 20.0, 10.0),
            _row("loopback", 1, 2, 14.0, 14.0), _row("delay-250ms", "auto", 2, 14.0, 14.0, 12),
            _row("outage-10s", "auto", 2, 21.0, 14.0),
            _row("loopback", 1, 3, 12.0, 12.0), _row("delay-250ms", "auto", 3, 15.0, 12.0, 13)]
    pooled = pool_rows(rows)
    assert [(g.profile, g.plan_depth) for g in pooled] == [("delay-250ms", "auto"),
                                                           ("outage-10s", "auto")]
    fast, cut = pooled
    assert fast.seeds == (1, 2, 3) and fast.readings == (11, 12, 13)
    assert fast.ratios == pytest.approx((1.2, 1.0, 1.25))
    assert fast.pooled_ratio == pytest.approx((12 + 14 + 15) / (10 + 14 + 12))
    assert fast.median_ratio == pytest.approx(1.2)
    assert cut.seeds == (1, 2) and cut.median_ratio == pytest.approx((2.0 + 1.5) / 2)
    assert cut.pooled_ratio == pytest.approx(41 / 24)
    with pytest.raises(ValueError, match="outage-10s .seed 4. has no loopback baseline"):
        pool_rows([_row("outage-10s", "auto", 4, 20.0, float("nan"))])


def test_auto_congestion_is_the_long_link_advice_on_the_5_s_link_only() -> None:
    assert profile_congestion("delay-5s", "auto") == LONG_LINK_CONGESTION == "cubic"
    for name in ("delay-250ms", "delay-1s-loss-10pc", "outage-10s", "outage-60s", "loopback"):
        assert profile_congestion(name, "auto") is None, name
    assert profile_congestion("delay-5s", "host") is None
    assert profile_congestion("delay-250ms", "reno") == "reno"
    assert profile_congestion("loopback", "reno") is None  # no link, no route to give it


def test_the_seeds_option_takes_lists_and_inclusive_ranges() -> None:
    assert _seeds(None, None) == ()
    assert _seeds(None, 3) == ()
    assert _seeds("1,3-5", None) == (1, 3, 4, 5)
    assert _seeds("-2, 7", None) == (-2, 7)
    for bad in ("", "1,,2", "5-3", "a-b"):
        with pytest.raises(ValueError, match="--seeds: expected integers"):
            _seeds(bad, None)


@pytest.mark.system
def test_a_bench_over_two_seeds_runs_each_against_its_own_baseline_and_pools_them(
        tmp_path: Path) -> None:
    out = tmp_path / "rows.json"
    p = subprocess.run([PYTHON, "-m", "ground", "bench", "link", "--profiles", "loopback",
                        "--plan-depth", "3", "--time-scale", "0.2", "--seeds", "1,2",
                        "--json", str(out), "--keep", str(tmp_path / "runs")],
                       env=env(), cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    rows = json.loads(out.read_text())
    assert [(r["seed"], r["profile"], r["plan_depth"]) for r in rows] == [
        (1, "loopback", 1), (1, "loopback", 3), (2, "loopback", 1), (2, "loopback", 3)]
    for seed in (1, 2):
        mine = [r for r in rows if r["seed"] == seed]
        assert all(r["loopback_wall_s"] == mine[0]["wall_s"] for r in mine)
        assert (tmp_path / "runs" / f"seed-{seed}" / "loopback-d3" / "edge.journal").exists()
    planned = [r for r in rows if r["plan_depth"] == 3]
    pooled = sum(r["wall_s"] for r in planned) / sum(r["loopback_wall_s"] for r in planned)
    assert "2 seeds: pooled" in p.stdout
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("loopback") and " 3 " in ln
                and "1:" in ln)
    assert f"{pooled:.2f}" in line.split()[2]
    assert "mission: scene circle:11,16,4.5, seed 2" in p.stdout
