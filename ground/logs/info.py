"""What a mission log holds, as plain data: :func:`info_dict` (``ii log info --json``, and
``log_info.json`` of ``ii report``).  Sizes in bytes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ground.logs.missionlog import load_mission


def info_dict(path: Path) -> dict[str, Any]:
    """Plain summary of the log at ``path`` (complete or truncated): mission, software, config,
    scene, readings and steps counted, the last reading, the result, events, takeovers (a pool
    worker's: the reading it took the mission over at, its name) and the steps replayed without
    their inquiry, protocol messages per topic and channels (encoding, schema, messages).
    Raises ``OSError``/``ValueError`` on an unreadable file."""
    log = load_mission(path)
    cfg = log.config or {}
    protocol: dict[str, int] = {}
    for p in log.protocol:
        protocol[p["topic"]] = protocol.get(p["topic"], 0) + 1
    result = log.result
    res_summary = None
    if result is not None:
        res_summary = {k: result.get(k) for k in ("converged", "stop_reason", "n_measurements",
                                                   "estimate", "models")}
    return {
        "file": str(path),
        "complete": log.complete,
        "truncated_at": log.error,
        "bytes": log.bytes_total,
        "mission_id": log.mission_id,
        "started_utc": log.started_utc,
        "software": log.software,
        "config": {k: cfg.get(k) for k in ("model", "seed", "max_measurements", "tolerance_cm",
                                           "n_live", "compare_models", "reachable")},
        "scene": log.scene,
        "readings": len(log.readings),
        "steps": len(log.steps),
        "last_reading": log.readings[-1] if log.readings else None,
        "result": res_summary,
        "events": [e.get("kind") for e in log.events],
        # a pool worker's takeover: where, by whom, and the steps it replayed without inquiry
        "takeovers": [{"at_reading": e.get("at_reading"), "worker": e.get("worker")}
                      for e in log.events if e.get("kind") == "takeover"],
        "replayed_steps": sum(1 for s in log.steps if s.get("replayed")),
        "protocol_messages": protocol,
        "messages": log.n_messages,
        "channels": {t: {"encoding": e, "schema": s, "messages": n}
                     for t, (e, s, n) in sorted(log.channels.items())},
    }


__all__ = ["info_dict"]
