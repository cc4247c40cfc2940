"""A scenario's ``[[obstacles]]``: static boxes, circles, segments and polygons in the field
(m), told apart by ``kind``; server/physics.py builds their bodies."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, Field

from server.fieldtypes import FROZEN, Length, Point


class _Model(BaseModel):
    model_config = FROZEN


class Box(_Model):
    kind: Literal["box"]
    min: Point
    max: Point


class Circle(_Model):
    kind: Literal["circle"]
    center: Point
    radius: Length


class Segment(_Model):
    kind: Literal["segment"]
    a: Point
    b: Point
    thickness: Length = 0.02


class Polygon(_Model):
    kind: Literal["polygon"]
    points: Annotated[list[Point], Field(min_length=3)]


Obstacle = Annotated[Box | Circle | Segment | Polygon, Field(discriminator="kind")]
