"""What a slice record does to the control (`control.slices.take_slice`), the one rule the
daemon's feedback and the in-process closed loop share: the geometry corrections learn from
straight slices, and only a usable one reaches the flow controller."""

from __future__ import annotations

import pytest

from cellctl.config import load_settings
from cellctl.control.slices import ControlInput, take_slice


class Learner:
    """Stands for GeometryCorrection: records what it was taught."""

    def __init__(self) -> None:
        self.seen: list[dict] = []

    def on_slice(self, record: dict) -> None:
        self.seen.append(record)


def record(**over) -> dict:
    r = {"type": "slice", "ok": True, "width_mm": 6.1, "target_width_mm": 6.0,
         "area_mm2": 8.0, "own_area_mm2": None, "turn_deg": 0.0, "s_mm": 20.0,
         "to_end_mm": 25.0, "base_step_mm": 0.0, "laid_robot_t": 12.5,
         "speed_laid_mm_s": 25.0}
    r.update(over)
    return r


@pytest.fixture(scope="module")
def settings():
    return load_settings(None, [])


def test_a_usable_slice_teaches_the_geometry_and_feeds_the_controller(settings) -> None:
    learner = Learner()
    use = take_slice(record(), settings, learner)
    assert use == ControlInput(12.5, 25.0, 8.0, settings.profiler.slice_mm)
    assert len(learner.seen) == 1


@pytest.mark.parametrize("over, learns", [
    ({"turn_deg": 30.0}, False),  # a corner: not this bead's section, for neither
    ({"s_mm": 2.0}, True),  # the start cap: the height is still the layer's
    ({"ok": False}, True),  # the geometry ignores a failed slice itself
    ({"width_mm": 13.0}, True),  # merged with the neighbours
    ({"base_step_mm": 0.8}, True),  # over the edge of a low spot in the layer below
])
def test_an_unusable_slice_does_not_reach_the_controller(settings, over, learns) -> None:
    learner = Learner()
    assert take_slice(record(**over), settings, learner) is None
    assert len(learner.seen) == int(learns)


def test_a_gap_is_neither_learnt_nor_used(settings) -> None:
    learner = Learner()
    assert take_slice({"type": "gap", "marks": 3}, settings, learner) is None
    assert not learner.seen
