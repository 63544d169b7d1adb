"""Shared pytest configuration.

* ``system``: every test of the modules in ``SYSTEM_MODULES`` (they start processes, Zenoh
  sessions, servers or network namespaces) and every ``link`` test gets this marker, so that
  ``pytest -m "not system and not slow"`` is the developers' fast subset (about a minute with
  ``-n 3``) and the
  default command still runs everything.
* ``link``: skipped, with its reason, where root is missing.
* ``root``: (full-disk tests mounting a small tmpfs) skipped, with its reason, where root is
  missing; these tests are ``system`` too.
"""

from __future__ import annotations

import os
import shutil

import pytest


def _link_skip_reason() -> str | None:
    if os.geteuid() != 0:
        return "link tests need root to create network namespaces and veth pairs (run as root)"
    if shutil.which("ip") is None:
        return "link tests need the `ip` command (iproute2) for network namespaces"
    return None


SYSTEM_MODULES = frozenset({
    "test_auto", "test_bad_input", "test_edge_hardening", "test_edge_log", "test_edge_storage",
    "test_edge_plans_zenoh", "test_edge_sessions", "test_edge_zenoh", "test_examples",
    "test_fleet", "test_fuzz_zenoh", "test_ground_disk_full",
    "test_ground_storage_error", "test_ground_trust", "test_link", "test_link_mission",
    "test_export", "test_live", "test_nxt_driver", "test_nxt_mission", "test_plan_cli",
    "test_plan_runtime", "test_pool", "test_pool_partition", "test_progress", "test_runtime",
    "test_security", "test_viewers",
})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    system = pytest.mark.system
    for item in items:
        module = item.module.__name__.rpartition(".")[2] if item.module else ""
        if module in SYSTEM_MODULES or "link" in item.keywords or "root" in item.keywords:
            item.add_marker(system)
    if os.geteuid() != 0:
        no_root = pytest.mark.skip(reason="needs root to mount a small tmpfs (run as root)")
        for item in items:
            if "root" in item.keywords:
                item.add_marker(no_root)
    reason = _link_skip_reason()
    if reason is None:
        return
    marker = pytest.mark.skip(reason=reason)
    for item in items:
        if "link" in item.keywords:
            item.add_marker(marker)
