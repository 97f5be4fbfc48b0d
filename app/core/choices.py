"""The option names users type, defined once (free of numpy, so the CLI can list them)."""

from __future__ import annotations

from typing import Literal, get_args

#: Height methods: auto (the camera's default), mohe (the paper's), vertical (exact with a pose).
MethodChoice = Literal["auto", "mohe", "vertical"]
METHODS: tuple[MethodChoice, ...] = get_args(MethodChoice)

#: How a frame is fed to the detector (see app.detection.detector).
InputMode = Literal["fixed", "native", "tiles", "guided"]
INPUT_MODES: tuple[InputMode, ...] = get_args(InputMode)

#: How a person's foot and head are found: their box's edges, or MoveNet's ankles and face.
PeopleChoice = Literal["box", "keypoints"]
PEOPLE: tuple[PeopleChoice, ...] = get_args(PeopleChoice)

#: What an object's foot and head points were taken from (its box, or its keypoints).
MeasuredFrom = Literal["box", "keypoints"]
