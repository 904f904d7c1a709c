"""Helpers of the simulator tests (a module, not conftest: importable by name)."""

from __future__ import annotations

#: A shortened validation path (+y then the diagonal) at 10 mm/s, with a dwell: motion,
#: constant velocity and standstill in ~2.6 k samples.
SHORT = {
    "vmax": 0.01,
    "waypoints": [[0.015, 0.015], [0.015, 0.035], [0.035, 0.015]],
    "dwell": 0.3,
    "lead_in": 0.2,
    "lead_out": 0.3,
}
