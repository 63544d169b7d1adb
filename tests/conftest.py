"""Shared pytest configuration: the `link` marker skips, with its reason, where root is missing."""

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


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    reason = _link_skip_reason()
    if reason is None:
        return
    marker = pytest.mark.skip(reason=reason)
    for item in items:
        if "link" in item.keywords:
            item.add_marker(marker)
