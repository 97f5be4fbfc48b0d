"""The per-frame options: one pydantic model for the /estimate query, /stream text messages
and the CLI, so a value is checked once, by one rule, with one error message."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from app.core.choices import InputMode, MethodChoice, PeopleChoice
from app.core.errors import InvalidOption, validation_detail


class EstimateOptions(BaseModel):
    """Per-frame options; None falls back to the camera profile's value."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    conf: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] | None = Field(
        None, description="detector confidence threshold c0; default the camera's"
    )
    classes: tuple[str, ...] | None = Field(
        None, description="class names to measure, comma-separated or repeated; default the "
        "camera's"
    )
    method: MethodChoice = Field(
        "auto", description="height method: auto (the camera's default), mohe or vertical"
    )
    input_mode: InputMode | None = Field(
        None, description="detector input mode: fixed, native, tiles or guided; default the "
        "camera's, else guided"
    )
    sigma_px: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = Field(
        None, description="image noise behind height_sigma_m, px; default the camera's"
    )
    people: PeopleChoice = Field(
        "box", description="people's foot and head from their box edges (box) or from "
        "MoveNet's ankles and face (keypoints: raised arms and hats do not count; needs the "
        "movenet-lightning model)"
    )
    include_implausible: bool = Field(
        False, description="measure objects whose height is outside their class's plausible "
        "range (or whose box is too small or a duplicate) as if there were no check"
    )

    @field_validator("classes", mode="before")
    @classmethod
    def _split_classes(cls, value: object) -> object:
        """``"person,car"``, ``["person", "car"]`` or repeated query values to a tuple."""
        if value is None:
            return None
        items: Iterable[object] = [value] if isinstance(value, str) else value  # type: ignore[assignment]
        if not isinstance(items, list | tuple) or not all(isinstance(i, str) for i in items):
            return value  # the type check names what was wrong
        names = tuple(n.strip() for item in items for n in str(item).split(",") if n.strip())
        return names or None

    @classmethod
    def parse(cls, values: dict[str, object], *, strict: bool = False) -> EstimateOptions:
        """Validate ``values``; InvalidOption (422) names each bad field and what is allowed."""
        try:
            return cls.model_validate(values, strict=strict)
        except ValidationError as exc:
            raise InvalidOption(validation_detail(exc)) from exc


class EstimateQuery(EstimateOptions):
    """The query of POST /estimate: the options plus the camera and the response form."""

    camera: Annotated[str, Field(max_length=128)] | None = Field(
        None, description="camera id; default MOHE_DEFAULT_CAMERA"
    )
    annotate: bool | Literal["tiles"] = Field(
        False, description="return the annotated JPEG; 'tiles' also draws the detector's "
        "high-resolution inputs"
    )

    def options(self) -> EstimateOptions:
        """The frame options alone."""
        return EstimateOptions.model_validate(self.model_dump(exclude={"camera", "annotate"}))


class StreamMessage(EstimateOptions):
    """A /stream text message: options to change (only those given), ``wait_for_ack``, an
    ``ack`` of a result and/or the next frame's ``seq``. Parsed strictly: ``"0.5"`` is no
    number and ``true`` no confidence."""

    seq: int | None = Field(None, description="the client's number for the next frame")
    ack: int | None = Field(None, description="acknowledges the result with this seq")
    wait_for_ack: bool | None = Field(
        None, description="send no result until the previous one is acknowledged"
    )

    def updates(self) -> dict[str, object]:
        """The option fields this message sets (the others keep their values)."""
        return {k: getattr(self, k) for k in self.model_fields_set if k in OPTION_FIELDS}


OPTION_FIELDS = frozenset(EstimateOptions.model_fields)
