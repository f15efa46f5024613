"""Tunable parameters of the bead profiler.

They live beside the profiler (not in the config package) so the profiler stays usable on its
own; the cell configuration embeds this model under the `profiler:` key.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from cellctl.profiler.sensor import SensorParams

Method = Literal["fit", "gradient"]
ShapeName = Literal["auto", "parabolic", "cosine", "elliptical", "box"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class FillParams(_Strict):
    """Thresholds on the groove depth between this bead and its neighbour.

    The ratio is the lowest surface point between the two crests over the lower crest height.
    """

    under_max: float = Field(0.25, ge=0.0, le=1.0, description="ratio at or below which a slice is 'under'")
    over_min: float = Field(0.90, ge=0.0, le=1.0, description="ratio at or above which a slice is 'over'")

    @model_validator(mode="after")
    def _ordered(self) -> FillParams:
        if self.under_max >= self.over_min:
            raise ValueError(
                f"under_max ({self.under_max}) must be below over_min ({self.over_min})"
            )
        return self


class GradientParams(_Strict):
    """The thesis's edge detector (section 3.3.5), kept as a baseline."""

    kernel: Literal["sobel", "prewitt"] = "sobel"
    gaussian: bool = Field(True, description="3x3 Gaussian smoothing before the gradient")


class ProfilerParams(_Strict):
    method: Method = "fit"
    slice_mm: float = Field(2.5, gt=0.0, le=50.0, description="slice length along travel")
    span_mm: float = Field(
        15.0, gt=1.0, le=200.0, description="half-width across travel of a frame slice without roi"
    )
    min_points: int = Field(20, ge=5, le=100000, description="fewest valid points a slice may have")
    min_bead_height_mm: float = Field(
        0.3, gt=0.0, le=50.0, description="a bead lower than this is not a bead"
    )
    shape: ShapeName = Field(
        "auto",
        description="cross-section family; 'auto' learns it along the bead (see docs/profiler.md)",
    )
    max_yaw_deg: float = Field(
        15.0, ge=0.0, le=45.0, description="largest bead-to-grid yaw the fit corrects for"
    )
    fill: FillParams = FillParams()
    gradient: GradientParams = GradientParams()
    sensor: SensorParams = SensorParams()
