"""The parameter table: every declared group, in the fixed order that gives MAVLink indices.

The groups live beside the code they tune (AHRS_ in madgwick.py, PF_ in particle_filter.py,
...); the two that belong to no single component, SYS_ (the loop) and SRV_ (the servo
mapping), are declared here.
"""

from __future__ import annotations

from firmware_app.control.gimbal_controller import CTL_PARAMS, MNT_PARAMS
from firmware_app.estimation import fusion as fusion_mod
from firmware_app.estimation import ground_flow as flow_mod
from firmware_app.estimation import ground_plane as gnd_mod
from firmware_app.estimation import gyro_cal as gcal_mod
from firmware_app.estimation import particle_filter as pf_mod
from firmware_app.estimation import segmenter as seg_mod
from firmware_app.estimation import skyline as sky_mod
from firmware_app.estimation.madgwick import PARAMS as AHRS_PARAMS
from firmware_app.params import Param, ParamGroup, ParamTable

SYS_PARAMS = ParamGroup(
    "SYS_",
    [
        Param(
            "IMU_TIMEOUT",
            float,
            0.1,
            range=(0.02, 2.0),
            units="s",
            doc="IMU silent this long: estimator invalid, servos hold",
        ),
        Param(
            "FRAME_LOG_N",
            int,
            20,
            range=(0, 1000),
            units="",
            doc="log one camera frame in N (0: none)",
        ),
        Param(
            "CAM_TIMEOUT",
            float,
            0.5,
            range=(0.05, 10.0),
            units="s",
            doc="no camera frame this long (camera enabled): camera unhealthy",
        ),
        Param(
            "FROZEN_N",
            int,
            3,
            range=(2, 100),
            units="",
            doc="this many identical frames in a row: camera frozen, frames not used",
        ),
        Param(
            "SPIN_US",
            int,
            1000,
            range=(0, 2000),
            units="us",
            doc="hw loop: busy-wait the last this-much of each tick's sleep (CPU vs precision)",
            reboot=True,
        ),
        Param(
            "VIS_PROC",
            int,
            1,
            range=(0, 1),
            units="",
            doc="wall-clock boards: vision in its own process (1) or a thread of the loop's (0)",
            reboot=True,
        ),
        Param(
            "RT_IO",
            int,
            0,
            range=(0, 1),
            units="",
            doc="with --rt-priority P: the bus and camera threads SCHED_FIFO at P-1 too",
            reboot=True,
        ),
        Param(
            "VIS_NICE",
            int,
            5,
            range=(0, 19),
            units="",
            doc="nice level of the vision process (the loop keeps the CPU it needs first)",
            reboot=True,
        ),
        Param(
            "SYSID",
            int,
            1,
            range=(1, 255),
            units="",
            doc="MAVLink system id (an autopilot's is adopted, MAV_ADOPT_SYSID)",
        ),
    ],
)
SRV_PARAMS = ParamGroup(
    "SRV_",
    [
        Param(
            "ROLL_ID",
            int,
            1,
            range=(0, 252),
            units="",
            doc="Dynamixel id of the roll servo",
            reboot=True,
        ),
        Param(
            "PIT_ID",
            int,
            2,
            range=(0, 252),
            units="",
            doc="Dynamixel id of the pitch servo",
            reboot=True,
        ),
        Param(
            "ROLL_CTR",
            int,
            2048,
            range=(0, 4095),
            units="tick",
            doc="roll servo tick at 0 rad",
            reboot=True,
        ),
        Param(
            "PIT_CTR",
            int,
            2048,
            range=(0, 4095),
            units="tick",
            doc="pitch servo tick at 0 rad",
            reboot=True,
        ),
        Param(
            "ROLL_DIR", int, 1, range=(-1, 1), units="", doc="roll direction (+1/-1)", reboot=True
        ),
        Param(
            "PIT_DIR", int, 1, range=(-1, 1), units="", doc="pitch direction (+1/-1)", reboot=True
        ),
        Param(
            "PROF_VEL",
            int,
            0,
            range=(0, 1023),
            units="0.229rpm",
            doc="Profile Velocity (0: unlimited)",
            reboot=True,
        ),
        Param(
            "REBOOT_N",
            int,
            3,
            range=(0, 20),
            units="",
            doc="servo hardware error: reboot it at most this many times per run (0: never)",
        ),
        Param(
            "REBOOT_S",
            float,
            1.0,
            range=(0.1, 30.0),
            units="s",
            doc="servo hardware error: wait this long before rebooting the servo",
        ),
    ],
)


def param_groups() -> list[ParamGroup]:
    """Every declared parameter group, in the fixed order that gives MAVLink indices."""
    from firmware_app.drivers.bno055 import PARAMS as BNO_PARAMS
    from firmware_app.estimation.accel_cal import PARAMS as INS_PARAMS
    from firmware_app.estimation.cam_imu import PARAMS as CAMIMU_PARAMS
    from firmware_app.estimation.panorama import PARAMS as PANO_PARAMS
    from firmware_app.telemetry.endpoint import PARAMS as MAV_PARAMS
    from firmware_app.vision import CAM_PARAMS

    return [
        SYS_PARAMS,
        AHRS_PARAMS,
        gcal_mod.PARAMS,
        CTL_PARAMS,
        MNT_PARAMS,
        SRV_PARAMS,
        CAM_PARAMS,
        seg_mod.PARAMS,
        sky_mod.PARAMS,
        gnd_mod.PARAMS,
        pf_mod.PARAMS,
        fusion_mod.PARAMS,
        MAV_PARAMS,
        flow_mod.PARAMS,
        INS_PARAMS,
        BNO_PARAMS,
        CAMIMU_PARAMS,
        PANO_PARAMS,
    ]


def build_param_table() -> ParamTable:
    return ParamTable(param_groups())
