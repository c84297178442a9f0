"""canplug plugin: sensor boards designed for canplug.

- ``canplug_imu``: a 6-axis IMU broadcasting orientation, angular rate and
  acceleration on its own timer (three broadcast streams), rates from the DBC's
  ``GenMsgCycleTime``: 100, 100 and 50 Hz. Its state interfaces are named as
  ros2_control's IMU sensor broadcaster reads them: ``<imu>/orientation.x``
  (``.w``, ``.y``, ``.z``), ``angular_velocity.x`` (rad/s) and
  ``linear_acceleration.x`` (m/s²); the old names (``orientation_x``, ...)
  still work for one release, with a warning.
- ``canplug_power_board``: a power / battery-management board answering
  queries (two query streams): its status by remote frame at 10 Hz,
  its firmware version by a register read, once.

Registered through the ``canplug`` entry-point group like any plugin.
"""

from __future__ import annotations

from pathlib import Path

from canplug import (
    AddressingSpec,
    DeviceType,
    DeviceTypeSpec,
    FeedbackSpec,
    PolicySpec,
    StateInterfaceSpec,
    hookimpl,
)

_HERE = Path(__file__).resolve().parent  # the DBC files are package data beside this module

__all__ = ["imu_device_type", "power_board_device_type", "canplug_device_types"]

_OFFSET = AddressingSpec(scheme="offset")


def _device(signal: str, stream: str | None = None) -> StateInterfaceSpec:
    return StateInterfaceSpec(signal=signal, scope="device", stream=stream)


def imu_device_type() -> DeviceType:
    """The broadcasting IMU."""
    return DeviceType(DeviceTypeSpec(
        name="canplug_imu",
        description="6-axis IMU board, broadcasting",
        dbc=_HERE / "canplug_imu.dbc",
        addressing=_OFFSET,
        feedback={
            "orientation": FeedbackSpec(message="IMU_Orientation", kind="broadcast"),
            "angular_rate": FeedbackSpec(message="IMU_AngularRate", kind="broadcast"),
            "acceleration": FeedbackSpec(message="IMU_Acceleration", kind="broadcast"),
        },
        # ros2_control's IMU sensor broadcaster reads <sensor>/orientation.x, ...
        state_interfaces={
            "orientation.w": _device("w"),
            "orientation.x": _device("x"),
            "orientation.y": _device("y"),
            "orientation.z": _device("z"),
            "angular_velocity.x": _device("rate_x"),
            "angular_velocity.y": _device("rate_y"),
            "angular_velocity.z": _device("rate_z"),
            "linear_acceleration.x": _device("accel_x"),
            "linear_acceleration.y": _device("accel_y"),
            "linear_acceleration.z": _device("accel_z"),
        },
        # the names before 0.2 (orientation_x, ...), kept for one release
        state_interface_aliases={f"{group}_{axis}": f"{group}.{axis}"
                                 for group, axes in (("orientation", "wxyz"),
                                                     ("angular_velocity", "xyz"),
                                                     ("linear_acceleration", "xyz"))
                                 for axis in axes},
        policy=PolicySpec(stale_timeout_ms=50.0, lost_timeout_ms=500.0, max_missed=None),
        sim_model="imu",
    ))


def power_board_device_type() -> DeviceType:
    """The query-answering power board."""
    return DeviceType(DeviceTypeSpec(
        name="canplug_power_board",
        description="power / battery-management board, query-response",
        dbc=_HERE / "canplug_power.dbc",
        addressing=_OFFSET,
        feedback={
            "status": FeedbackSpec(message="PWR_Status", kind="query", remote=True, rate_hz=10.0,
                                   timeout_ms=20.0, retries=1),
            "firmware": FeedbackSpec(message="PWR_Version", kind="query", request="PWR_Request",
                                     payload={"register_id": 1}, match={"register_id": 1},
                                     timeout_ms=50.0, retries=3),
        },
        state_interfaces={
            "bus_voltage": _device("bus_voltage"),
            "current": _device("current"),
            "temperature": _device("temperature"),
            "state_of_charge": _device("state_of_charge"),
            "firmware_major": _device("major", stream="firmware"),
            "firmware_minor": _device("minor", stream="firmware"),
            "firmware_patch": _device("patch", stream="firmware"),
        },
        policy=PolicySpec(stale_timeout_ms=300.0, lost_timeout_ms=1000.0, max_missed=3),
        sim_model="power_board",
    ))


@hookimpl
def canplug_device_types() -> list[DeviceType]:
    """The IMU and the power board."""
    return [imu_device_type(), power_board_device_type()]
