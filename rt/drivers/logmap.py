"""Which drive-log column each DBC signal carries (docs/LOG_FORMAT.md <-> dbc/rt.dbc).

The one table that the replay encoder, ``rt replay decode`` and the tests share.
Log columns with no signal here (``steer_rad``, ``true_*``) are not carried on CAN.
"""
from __future__ import annotations

CORNERS = ("fl", "fr", "rl", "rr")

#: message -> {signal: log column}
SIGNAL_COLUMNS: dict[str, dict[str, str]] = {
    **{f"STRUT_{c.upper()}": {"STRUT_FORCE": f"strut_force_{c}_N", "STRUT_DISP": f"strut_disp_{c}_m",
                              "AZ_BODY": f"az_body_{c}_mps2", "AZ_UNSPRUNG": f"az_unsprung_{c}_mps2"}
       for c in CORNERS},
    "IMU_MOTION": {"AX": "ax_mps2", "AY": "ay_mps2", "YAW_RATE": "yaw_rate_radps"},
    "IMU_AUX": {"AZ": "az_mps2", "ROLL_RATE": "roll_rate_radps", "PITCH_RATE": "pitch_rate_radps"},
    "VEHICLE_SPEED": {"SPEED": "speed_mps"},
}

#: the sensor messages, in the order a sender puts them on the bus each cycle
SENSOR_MESSAGES = tuple(SIGNAL_COLUMNS)
