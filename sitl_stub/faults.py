"""Faults on the sim clock: GPS glitch and outage, link cut, reboot.

Packet loss and corruption are per link and live in endpoints.Link; this
module says, for a sim time ``t`` (s), which of the timed faults are on.
"""

from __future__ import annotations

from dataclasses import dataclass

from sitl_stub.world import Faults

__all__ = ["FaultState"]


@dataclass
class FaultState:
    """The timed faults of one run, and the reboot in progress if any."""

    faults: Faults
    reboot_done: bool = False
    silent_until: float | None = None   # sim s: the autopilot is rebooting until then

    def gps_glitch(self, t: float):
        """ENU offset (m) added to GPS fixes at ``t``, or None."""
        g = self.faults.gps_glitch
        return g.offset if g is not None and g.active(t) else None

    def gps_outage(self, t: float) -> bool:
        """True while the GPS has no fix at sim time ``t`` (s)."""
        g = self.faults.gps_outage
        return g is not None and g.active(t)

    def link_cut(self, t: float) -> bool:
        """True while every link is silent at sim time ``t`` (s)."""
        g = self.faults.link_cut
        return g is not None and g.active(t)

    def reboot_due(self, t: float) -> bool:
        """True once, when the world's reboot time has come."""
        r = self.faults.reboot_at
        if r is None or self.reboot_done or t < r:
            return False
        self.reboot_done = True
        return True
