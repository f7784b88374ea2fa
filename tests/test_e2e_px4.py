"""``splinegon serve`` against the real PX4 SITL with its built-in SIH fixed wing (issue 11).

PX4 (``../shared/px4/run-px4`` or ``$RUN_PX4``; otherwise the test skips and
says why) runs in a temporary directory on a free instance number N at
PX4_SIM_SPEED_FACTOR 5, with its home at the world's vehicle start. Its
onboard link sends to UDP 14540+N: the laser proxy listens there
(``--attach udpin:``) and ``serve --start`` flies through it. PX4 differs
from ArduPilot where the service must know it: AUTO.MISSION modes, no home
item in a mission, bytewise INT32 parameters (MIS_TKO_LAND_REQ=0 before a
mission without a landing), HIGHRES_IMU only when asked, GPS_RAW_INT with no
time stamp. PX4's own GLOBAL_POSITION_INT is recorded from its
ground-station link (UDP 18570+N, which answers the first peer that speaks
to it), and the mission it holds is downloaded at the end by an independent
MAVSDK on the onboard link's port, once the proxy has let go of it.

The same assertions as tests/test_e2e_ardupilot.py, on one world.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from autopilot_sitl import Px4, _home_of, find_px4, fly, fly_until_passed
from test_e2e_ardupilot import MARGIN, MEAN_ERROR_GOAL_M, RETRIES, figures

RUN_PX4, WHY = find_px4()
pytestmark = [pytest.mark.e2e, pytest.mark.skipif(RUN_PX4 is None, reason=WHY)]

WORLD = Path(__file__).with_name("e2e_worlds") / "px4_circle_bean.toml"
#: PX4_SIM_SPEED_FACTOR (issue 11: 5 or more)
SPEED = 5.0
MAX_WALL_S = 420.0


@pytest.mark.timeout((1 + RETRIES) * (MAX_WALL_S + 120))
def test_serve_against_px4(tmp_path):
    from sitl_stub.world import load_world

    world = load_world(WORLD)

    def one(work):
        px4 = Px4(RUN_PX4, work / "px4", _home_of(world)[:3], speed=SPEED)
        with px4:
            n = px4.instance
            flight = fly(px4, WORLD, work, upstream=f"udpin:127.0.0.1:{px4.onboard_port}",
                         spare=f"udpout:127.0.0.1:{18570 + n}",
                         download_url=f"udpin://127.0.0.1:{px4.onboard_port}", max_wall_s=MAX_WALL_S)
        return flight, figures(flight, world, home_item=False)

    fly_until_passed("px4", one, tmp_path, RETRIES, MARGIN, MEAN_ERROR_GOAL_M)
