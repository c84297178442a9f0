"""canplug plugin: sensor boards designed for canplug.

- ``canplug_imu``: a 6-axis IMU broadcasting orientation, angular rate and
  acceleration on its own timer (pattern ``broadcast``), rates from the DBC's
  ``GenMsgCycleTime``: 100, 100 and 50 Hz.
- ``canplug_power_board``: a power / battery-management board answering
  queries (pattern ``query_response``): its status by remote frame at 10 Hz,
  its firmware version by a register read, once.

Registered through the ``canplug`` entry-point group like any plugin.
"""

from __future__ import annotations

from canplug import (
    AddressingSpec,
    DeviceType,
    DeviceTypeSpec,
    InterfaceSpec,
    MessageSpec,
    PolicySpec,
    QuerySpec,
    hookimpl,
)
from canplug_dbc import dbc_path

__all__ = ["imu_device_type", "power_board_device_type", "canplug_device_types"]

_OFFSET = AddressingSpec(scheme="offset")


def _device(signal: str, message: str | None = None, query: str | None = None) -> InterfaceSpec:
    return InterfaceSpec(signal=signal, scope="device", message=message, query=query)


def imu_device_type() -> DeviceType:
    """The broadcasting IMU."""
    return DeviceType(DeviceTypeSpec(
        name="canplug_imu",
        description="6-axis IMU board, broadcasting",
        dbc=dbc_path("canplug_imu.dbc"),
        pattern="broadcast",
        broadcasts=tuple(MessageSpec(message=m, addressing=_OFFSET, stale_after_cycles=3)
                         for m in ("IMU_Orientation", "IMU_AngularRate", "IMU_Acceleration")),
        state_interfaces={
            "orientation_w": _device("w"),
            "orientation_x": _device("x"),
            "orientation_y": _device("y"),
            "orientation_z": _device("z"),
            "angular_velocity_x": _device("rate_x"),
            "angular_velocity_y": _device("rate_y"),
            "angular_velocity_z": _device("rate_z"),
            "linear_acceleration_x": _device("accel_x"),
            "linear_acceleration_y": _device("accel_y"),
            "linear_acceleration_z": _device("accel_z"),
        },
        policy=PolicySpec(stale_timeout_ms=50.0, lost_timeout_ms=500.0, max_missed=None),
        sim_model="imu",
    ))


def power_board_device_type() -> DeviceType:
    """The query-answering power board."""
    status = MessageSpec(message="PWR_Status", addressing=_OFFSET)
    return DeviceType(DeviceTypeSpec(
        name="canplug_power_board",
        description="power / battery-management board, query-response",
        dbc=dbc_path("canplug_power.dbc"),
        pattern="query_response",
        queries=(
            QuerySpec(name="status", remote=True, response=status, rate_hz=10.0,
                      timeout_ms=20.0, retries=1),
            QuerySpec(name="firmware",
                      request=MessageSpec(message="PWR_Request", addressing=_OFFSET),
                      payload={"register_id": 1},
                      response=MessageSpec(message="PWR_Version", addressing=_OFFSET),
                      match={"register_id": 1}, timeout_ms=50.0, retries=3),
        ),
        state_interfaces={
            "bus_voltage": _device("bus_voltage"),
            "current": _device("current"),
            "temperature": _device("temperature"),
            "state_of_charge": _device("state_of_charge"),
            "firmware_major": _device("major", query="firmware"),
            "firmware_minor": _device("minor", query="firmware"),
            "firmware_patch": _device("patch", query="firmware"),
        },
        policy=PolicySpec(stale_timeout_ms=300.0, lost_timeout_ms=1000.0, max_missed=3),
        sim_model="power_board",
    ))


@hookimpl
def canplug_device_types() -> list[DeviceType]:
    """The IMU and the power board."""
    return [imu_device_type(), power_board_device_type()]
