"""The ``[driver]`` table of a scenario: where a trial's real robots are and how they are
reached (docs/robots.md); server/drivers builds a driver from it."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, Field

from server.fieldtypes import FROZEN, Finite, Positive, Speed, Topic


class _Model(BaseModel):
    model_config = FROZEN


class Driver(_Model):
    """Real robots (issue 5): where the velocity commands go and, in ``closed`` mode, where
    the measured positions come from. See docs/robots.md. Fields that belong to another
    ``kind`` are refused, so a typo in ``kind`` cannot pass silently."""

    kind: Literal["rosbridge", "omni-serial", "udp"]
    mode: Literal["mirror", "closed"] = "mirror"
    """``mirror``: the simulation stays the plant and the robots get the same velocities (a
    dry run); ``closed``: the robots are the plant, their measured poses are the positions."""
    max_speed: Speed = 0.3
    """Speed limit per robot applied before a command leaves the process (m/s)."""
    max_accel: Positive = 1.0
    """Acceleration limit per robot (m/s^2): |v[k] - v[k-1]| <= max_accel * dt."""
    pose_timeout: Positive = 0.2
    """A pose older than this (s) stops the robots and makes the driver unhealthy."""
    command_timeout: Positive = 0.5
    """Dead-man (s): with no new command for this long the driver sends zero by itself."""
    # rosbridge
    url: str = "ws://127.0.0.1:9090"
    """rosbridge websocket, ``ws://host:port``."""
    cmd_topic: Topic = "/robot{i}/cmd_vel"
    """geometry_msgs/Twist topic per robot; ``{i}`` is the 1-based robot id."""
    pose_topic: Topic | None = "/robot{i}/pose"
    """geometry_msgs/PoseStamped topic per robot; ``{i}`` is the 1-based robot id."""
    cmd_frame: Literal["body", "world"] = "body"
    """Frame of the Twist: ``body`` (the ROS convention for cmd_vel: rotated by the measured
    heading) or ``world``."""
    # udp
    host: str = "127.0.0.1"
    """Where command datagrams go."""
    send_port: Annotated[int, Field(ge=1, le=65535)] = 9870
    listen_port: Annotated[int, Field(ge=0, le=65535)] = 9871
    """Local UDP port that receives pose datagrams, on 127.0.0.1 unless listen_host says
    otherwise (0: any free port)."""
    listen_host: str = "127.0.0.1"
    # omni-serial
    port: str = "/dev/rfcomm0"
    """Serial device (a Bluetooth SPP link appears as one, e.g. /dev/rfcomm0)."""
    baud: Annotated[int, Field(ge=300, le=4_000_000)] = 115200
    wheel_angles: list[Finite] = [90.0, 210.0, 330.0]
    """Angle of each wheel's position around the base from the body x axis (degrees); 3 or
    4 wheels, each driving tangentially (counter-clockwise positive)."""
    wheel_radius: Positive = 0.024
    """m."""
    base_radius: Positive = 0.06
    """Distance from the base centre to each wheel (m)."""
    pose_source: Literal["serial", "udp", "none"] = "serial"
    """omni-serial: where poses come from: pose frames on the same serial link, pose
    datagrams on ``listen_port`` (a camera tracker), or none (mirror mode only: heading 0)."""
