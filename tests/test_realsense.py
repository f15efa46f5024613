"""devices.realsense: the pure helpers (no SDK, no camera), the driver's frame handling against
stub SDK objects, the real SDK with no camera attached (importorskip), the missing extra, and
a contract test against a real camera (marked `realsense`; skipped when none is connected)."""

from __future__ import annotations

import os
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from devices.camera import CameraError, CameraInfo, CameraTimeout, DepthCamera
from devices.realsense import (
    D400_PRESETS,
    SR300_PRESETS,
    ClockOffset,
    DeviceSummary,
    RealSenseCamera,
    RealSenseSettings,
    choose_stream_mode,
    describe_modes,
    distortion_coeffs,
    exposure_pc_t,
    intrinsics_matrix,
    preset_value,
    readout_to_mid_exposure_ms,
    select_device,
    wall_to_monotonic,
)

# `realsense` is the marker for tests that need a camera. pyproject's markers must list it
# (--strict-markers refuses an unknown one); until they do, the contract test carries only the
# registered `hardware` marker.
try:
    _REALSENSE = pytest.mark.realsense
except pytest.fail.Exception:
    _REALSENSE = pytest.mark.hardware

D405_MODES = [(w, h, f, "z16") for (w, h), rates in {
    (1280, 720): (5, 15, 30), (848, 480): (5, 15, 30, 60, 90), (640, 480): (5, 15, 30, 60, 90),
}.items() for f in rates] + [(848, 480, 30, "y8"), (848, 480, 30, "rgb8")]


# ---------------------------------------------------------------- settings

def test_settings_defaults_are_the_d405_at_848x480_90fps():
    s = RealSenseSettings()
    assert (s.model, s.width, s.height, s.fps, s.global_time) == ("d405", 848, 480, 90, True)
    assert s.exposure_us is None and s.depth_units_m is None


@pytest.mark.parametrize("field", [{"laser_power": 150.0}, {"emitter_enabled": True},
                                   {"emitter_enabled": False}])
def test_d405_has_no_projector(field):
    with pytest.raises(ValueError, match="D405 has no IR projector") as err:
        RealSenseSettings(model="d405", **field)
    assert "laser_power and emitter_enabled must be null" in str(err.value)


def test_sr300_takes_projector_settings():
    s = RealSenseSettings(model="sr300", width=640, height=480, fps=60, laser_power=16.0,
                          visual_preset="short_range")
    assert s.laser_power == 16.0


@pytest.mark.parametrize("kwargs, match", [
    ({"model": "d435"}, "camera.model must be one of d405, sr300"),
    ({"fps": 29.97}, "camera.fps must be a positive whole number"),
    ({"width": 0}, "camera.width"),
    ({"depth_units_m": 0.0}, "depth_units_m must be > 0"),
    ({"exposure_us": -1.0}, "exposure_us must be > 0"),
    ({"serial": " "}, "serial must be null or a serial number"),
    ({"visual_preset": "short_range"}, "not a D405 preset; use one of: custom, default"),
])
def test_settings_reject_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RealSenseSettings(**kwargs)


def test_settings_take_whole_float_fps_from_yaml():
    assert RealSenseSettings(fps=90.0).fps == 90 and isinstance(RealSenseSettings(fps=90.0).fps, int)


# ---------------------------------------------------------------- presets

def test_preset_names_are_normalised():
    assert preset_value("d405", "high_accuracy") == 3
    assert preset_value("d405", "High Accuracy") == 3
    assert preset_value("d405", "high-density") == 4
    assert preset_value("sr300", "short_range") == SR300_PRESETS["short_range"] == 0
    assert preset_value("sr300", "Default") == 8


def test_unknown_preset_lists_the_names():
    with pytest.raises(ValueError) as err:
        preset_value("sr300", "high_accuracy")
    assert "short_range" in str(err.value) and "long_range" in str(err.value)


def test_preset_tables_match_the_sdk():
    rs = pytest.importorskip("pyrealsense2")
    sdk = {name: int(v) for name, v in rs.rs400_visual_preset.__members__.items()}
    for name, value in D400_PRESETS.items():
        assert sdk.get(name, value) == value, name
    assert preset_value("d405", "high_accuracy", rs) == int(rs.rs400_visual_preset.high_accuracy)
    # SDKs from 2.54 on no longer export the SR300 enum: the rs_option.h copy answers.
    if not hasattr(rs, "sr300_visual_preset"):
        assert preset_value("sr300", "mid_range", rs) == 9


# ---------------------------------------------------------------- stream modes

def test_exact_mode_is_chosen():
    assert choose_stream_mode(D405_MODES, 848, 480, 90) == (848, 480, 90, "z16")


def test_missing_mode_lists_the_offered_ones():
    with pytest.raises(CameraError) as err:
        choose_stream_mode(D405_MODES, 1280, 720, 90, device="Intel RealSense D405 (serial 1)")
    text = str(err.value)
    assert "does not offer 1280x720 at 90 fps" in text
    assert "1280x720 @ 5/15/30 fps; 848x480 @ 5/15/30/60/90 fps; 640x480 @ 5/15/30/60/90 fps" in text
    assert "camera.width" in text and "USB" not in text


def test_usb2_link_is_named_in_the_error():
    usb2 = [(640, 480, 15, "z16"), (480, 270, 60, "z16")]
    with pytest.raises(CameraError, match=r"USB 2\.1, which carries only a subset.*USB 3 port"):
        choose_stream_mode(usb2, 848, 480, 90, usb="2.1")


def test_no_z16_stream():
    with pytest.raises(CameraError, match="offers no z16 depth stream"):
        choose_stream_mode([(640, 480, 30, "y8")], 640, 480, 30)
    assert describe_modes([]) == "none"


# ---------------------------------------------------------------- intrinsics

def test_k_from_intrinsics_like_object():
    intr = SimpleNamespace(fx=430.5, fy=430.1, ppx=421.2, ppy=238.7, coeffs=[0.0] * 5)
    K = intrinsics_matrix(intr)
    assert np.array_equal(K, [[430.5, 0, 421.2], [0, 430.1, 238.7], [0, 0, 1]])
    info = CameraInfo(model="D405", serial="1", width=848, height=480, fps=90, K=K,
                      distortion=distortion_coeffs(intr))
    assert info.distortion == ()
    assert distortion_coeffs(SimpleNamespace(coeffs=[0.1, -0.2, 0, 0, 0.01])) == (0.1, -0.2, 0.0, 0.0, 0.01)


def test_k_from_sdk_intrinsics():
    rs = pytest.importorskip("pyrealsense2")
    intr = rs.intrinsics()
    intr.fx, intr.fy, intr.ppx, intr.ppy = 600.0, 601.0, 320.0, 240.0
    assert intrinsics_matrix(intr)[0, 0] == 600.0 and intrinsics_matrix(intr)[1, 2] == 240.0
    assert distortion_coeffs(intr) == ()


# ---------------------------------------------------------------- time

def test_wall_to_monotonic():
    # a stamp 12 ms old on the wall clock is 12 ms old on the monotonic one
    assert wall_to_monotonic(1_700_000_000_000.0, 1_700_000_000.012, 5000.0) == pytest.approx(4999.988)


def _clocks(mono_reads, wall_reads):
    mono, wall = iter(mono_reads), iter(wall_reads)
    return (lambda: next(wall)), (lambda: next(mono))


def test_clock_offset_uses_the_bracket_midpoint():
    wall, mono = _clocks([100.0, 100.00001, 200.0, 200.0], [1000.0, 2000.0])
    c = ClockOffset(wall=wall, mono=mono)
    assert c.sample() == pytest.approx(100.000005 - 1000.0)
    assert c.to_monotonic(1_000_000.0) == pytest.approx(1000.0 + (200.0 - 2000.0))


def test_clock_offset_keeps_the_last_good_offset_when_interrupted():
    # first read is tight; then three reads each interrupted for 5 ms (with an apparent 1 s
    # wall step that is really the interruption): the good offset stays
    wall, mono = _clocks([10.0, 10.0, 20.0, 20.005, 21.0, 21.005, 22.0, 22.005],
                         [0.0, 11.0, 12.0, 13.0])
    c = ClockOffset(wall=wall, mono=mono)
    good = c.sample()
    assert c.sample() == good and c.rejected == 1


def test_clock_offset_follows_a_wall_step_at_once():
    wall, mono = _clocks([10.0, 10.0, 20.0, 20.0], [0.0, 5.0])  # wall stepped by -5 s
    c = ClockOffset(wall=wall, mono=mono)
    assert c.sample() == 10.0 and c.sample() == 15.0


def test_clock_offset_on_the_real_clocks():
    import time
    c = ClockOffset()
    m0 = time.monotonic()
    w = time.time()
    m1 = time.monotonic()  # the true offset lies in [m0 - w, m1 - w], however busy the machine
    assert m0 - w - 0.01 <= c.sample() <= m1 - w + 0.01


@pytest.mark.parametrize("frame_us, sensor_us, exposure_us, shift_ms", [
    (1_000_000, 996_500, 7000, 3.5),     # sensor_timestamp = frame - exposure/2
    (100, (1 << 32) - 3400, None, 3.5),   # the 32-bit device clock wrapped in between
    (None, None, 8000, 4.0),              # only the exposure: its half
    (1000, None, None, None),             # nothing to go on: no shift
    (0, 10_000_000, 2000, 1.0),           # garbage sensor stamp: fall back to the exposure
])
def test_readout_to_mid_exposure(frame_us, sensor_us, exposure_us, shift_ms):
    assert readout_to_mid_exposure_ms(frame_us, sensor_us, exposure_us) == shift_ms


def test_exposure_pc_t_domains():
    assert exposure_pc_t(2_000_000.0, "global_time", 4.0, 77.0, -1990.0) == (pytest.approx(9.996), True)
    assert exposure_pc_t(2_000_000.0, "global_time", None, 77.0, -1990.0) == (pytest.approx(10.0), True)
    assert exposure_pc_t(2_000_000.0, "system_time", 4.0, 77.0, -1990.0) == (77.0, False)
    assert exposure_pc_t(123.0, "hardware_clock", 4.0, 77.0, None) == (77.0, False)


# ---------------------------------------------------------------- which device

D405 = DeviceSummary("Intel RealSense D405", "218622270001", "D400", "3.2")
D405B = DeviceSummary("Intel RealSense D405", "218622270002", "D400", "3.2")
D435 = DeviceSummary("Intel RealSense D435", "843112070003", "D400", "3.2")


def test_no_device_names_none_and_what_to_check():
    with pytest.raises(CameraError) as err:
        select_device([], "d405", None)
    text = str(err.value)
    for part in ("connected: none", "USB 3", "udev rules", "rs-enumerate-devices", "camera.driver: fake"):
        assert part in text


def test_sr300_on_a_new_sdk_says_it_is_unsupported():
    with pytest.raises(CameraError, match=r"dropped the SR300/SR305 after 2\.50\.0.*2\.59\.1"):
        select_device([], "sr300", None, sdk_version="2.59.1")
    with pytest.raises(CameraError) as err:
        select_device([], "sr300", None, sdk_version="2.50.0")
    assert "dropped" not in str(err.value)


def test_device_choice():
    assert select_device([D435, D405], "d405", None) == 1
    assert select_device([D405, D405B], "d405", "218622270002") == 1
    with pytest.raises(CameraError, match=r"no RealSense camera with serial 999 \(connected: Intel "
                                          r"RealSense D405 \(serial 218622270001, D400, USB 3\.2\)"):
        select_device([D405], "d405", "999")
    with pytest.raises(CameraError, match="camera.model is d405 but no D405 is connected.*D435"):
        select_device([D435], "d405", None)
    with pytest.raises(CameraError, match="camera.model is sr300 but the camera with serial"):
        select_device([D405], "sr300", "218622270001")
    with pytest.raises(CameraError, match="2 D405 cameras are connected.*camera.realsense.serial"):
        select_device([D405, D405B], "d405", None)


# ---------------------------------------------------------------- the driver without an SDK

def test_missing_extra_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # what `import` sees when it is absent
    with pytest.raises(CameraError) as err:
        RealSenseCamera(RealSenseSettings()).start()
    text = str(err.value)
    assert "the optional 'realsense' extra is missing" in text
    assert "pip install 'cellctl[realsense]'" in text
    assert ".venv/bin/pip install -e '.[realsense]'" in text
    assert "`camera.driver: fake` runs without a camera" in text


def test_not_started():
    cam = RealSenseCamera(RealSenseSettings())
    with pytest.raises(CameraError, match="not started"):
        cam.read(0.1)
    with pytest.raises(CameraError, match="only after start"):
        _ = cam.info
    cam.stop()
    cam.stop()  # safe twice


# ---------------------------------------------------------------- frame handling (stub SDK objects)

def _enum(name):
    return SimpleNamespace(name=name)


STUB_RS = SimpleNamespace(frame_metadata_value=SimpleNamespace(
    frame_timestamp=_enum("frame_timestamp"), sensor_timestamp=_enum("sensor_timestamp"),
    actual_exposure=_enum("actual_exposure")))


class StubDepth:
    """The parts of an rs.depth_frame the driver reads."""

    def __init__(self, data, ts_ms, domain, number, md):
        self.data, self.ts_ms, self.domain, self.number, self.md = data, ts_ms, domain, number, md

    def __bool__(self):
        return True

    def get_data(self):
        return self.data

    def get_timestamp(self):
        return self.ts_ms

    def get_frame_timestamp_domain(self):
        return _enum(self.domain)

    def get_frame_number(self):
        return self.number

    def supports_frame_metadata(self, key):
        return key.name in self.md

    def get_frame_metadata(self, key):
        return self.md[key.name]


class StubPipeline:
    def __init__(self, frames=(), error=None):
        self.frames, self.error, self.waits, self.stopped = list(frames), error, [], 0

    def wait_for_frames(self, timeout_ms):
        self.waits.append(timeout_ms)
        if self.error:
            raise RuntimeError(self.error)
        return SimpleNamespace(get_depth_frame=lambda: self.frames.pop(0))

    def stop(self):
        self.stopped += 1


def _started(pipeline, source="device", clock=None):
    """A camera in the state start() leaves it in, around a stub pipeline."""
    cam = RealSenseCamera(RealSenseSettings(), clock=clock)
    cam._rs, cam._pipeline = STUB_RS, pipeline
    cam._info = CameraInfo(model="D405", serial="218622270001", width=4, height=3, fps=90,
                           K=np.eye(3), depth_scale_m=1e-4, timestamp_source=source)
    return cam


def test_read_converts_a_global_stamp_to_mid_exposure_on_the_monotonic_clock():
    sdk_buffer = np.arange(12, dtype=np.uint16).reshape(3, 4)
    md = {"frame_timestamp": 5_000_000, "sensor_timestamp": 4_996_000, "actual_exposure": 8000}
    depth = StubDepth(sdk_buffer, 1_700_000_000_123.0, "global_time", 41, md)
    offset = SimpleNamespace(sample=lambda: -1_699_999_000.0)  # monotonic - wall
    cam = _started(StubPipeline([depth]), clock=offset)
    assert isinstance(cam, DepthCamera)
    frame = cam.read(0.25)
    assert cam._pipeline.waits == [250]
    assert frame.pc_t == pytest.approx(1000.123 - 0.004)  # 4 ms before readout began
    assert frame.device_t == pytest.approx(4.996) and frame.counter == 41
    assert frame.depth.dtype == np.uint16 and frame.depth.shape == (3, 4)
    sdk_buffer[:] = 0  # the SDK reuses its buffer: the frame must not see it
    assert frame.depth[2, 3] == 11 and frame.depth_scale_m == 1e-4
    assert cam.arrival_fallbacks == 0


def test_read_stamps_on_arrival_without_a_global_stamp():
    depth = StubDepth(np.zeros((3, 4), np.uint16), 1_700_000_000_123.0, "system_time", 7, {})
    cam = _started(StubPipeline([depth]), source="device")
    frame = cam.read(1.0)
    assert frame.pc_t == frame.arrival_pc_t and frame.device_t is None
    assert cam.arrival_fallbacks == 1


def test_read_timeout_names_the_timeout_and_the_device():
    cam = _started(StubPipeline(error="Frame didn't arrive within 500"))
    cam._label = "Intel RealSense D405 (serial 218622270001, D400, USB 3.2)"
    with pytest.raises(CameraTimeout) as err:
        cam.read(0.5)
    text = str(err.value)
    assert "within 0.5 s" in text and "serial 218622270001" in text and "didn't arrive" in text
    cam.stop()
    cam.stop()
    with pytest.raises(CameraError, match="not started"):
        cam.read(0.5)


# ---------------------------------------------------------------- start() against a stand-in SDK
# A stand-in for the part of pyrealsense2 that start() touches, so the glue (device choice,
# option order, unit check, warm-up, CameraInfo) runs without a camera. The names it answers
# to are checked against the real module in test_sdk_api_names_the_driver_uses; how a real
# device behaves is the contract test's job.

class _Names:
    """rs.option, rs.stream, ...: any member, compared by name like the SDK's enums."""

    def __getattr__(self, name):
        return _enum(name)


class FakeProfile:
    def __init__(self, w, h, fps, fmt="z16"):
        self.w, self.h, self.rate, self.fmt = w, h, fps, fmt

    def stream_type(self):
        return _enum("depth")

    def is_video_stream_profile(self):
        return True

    def as_video_stream_profile(self):
        return self

    def width(self):
        return self.w

    def height(self):
        return self.h

    def fps(self):
        return self.rate

    def format(self):
        return _enum(self.fmt)

    def get_intrinsics(self):
        return SimpleNamespace(width=self.w, height=self.h, fx=430.0, fy=431.0, ppx=self.w / 2,
                               ppy=self.h / 2, model=_enum("brown_conrady"), coeffs=[0.0] * 5)


class FakeSensor:
    def __init__(self, options, modes, fixed_scale=None):
        self.ranges = {name: SimpleNamespace(min=lo, max=hi, step=st, default=lo)
                       for name, (lo, hi, st) in options.items()}
        self.modes, self.fixed_scale, self.set_log = modes, fixed_scale, []

    def supports(self, key):
        return key.name in self.ranges

    def get_option_range(self, key):
        return self.ranges[key.name]

    def set_option(self, key, value):
        self.set_log.append((key.name, value))

    def get_depth_scale(self):
        units = [v for name, v in self.set_log if name == "depth_units"]
        return units[-1] if units else (self.fixed_scale or 0.001)

    def get_stream_profiles(self):
        return [FakeProfile(*m) for m in self.modes]


class FakeDevice:
    def __init__(self, name, serial, line, sensor):
        self.info = {"name": name, "serial_number": serial, "product_line": line,
                     "usb_type_descriptor": "3.2", "firmware_version": "5.16.0.1"}
        self.sensor = sensor

    def supports(self, key):
        return key.name in self.info

    def get_info(self, key):
        return self.info[key.name]

    def first_depth_sensor(self):
        return self.sensor


def fake_sdk(device, domains):
    """A pyrealsense2 stand-in with one device whose frames come in the given stamp domains."""
    state = SimpleNamespace(config=None, started=0, stopped=0)
    frames = iter(StubDepth(np.ones((480, 848), np.uint16), 1000.0 * i, d, i, {})
                  for i, d in enumerate(domains))

    class Config:
        def __init__(self):
            self.device, self.stream = None, None
            state.config = self

        def enable_device(self, serial):
            self.device = serial

        def enable_stream(self, stream, w, h, fmt, fps):
            self.stream = (stream.name, w, h, fmt.name, fps)

    class Pipeline:
        def __init__(self, ctx):
            pass

        def start(self, cfg):
            state.started += 1
            _, w, h, _, fps = cfg.stream
            return SimpleNamespace(get_device=lambda: device,
                                   get_stream=lambda stream: FakeProfile(w, h, fps))

        def wait_for_frames(self, timeout_ms):
            frame = next(frames)
            return SimpleNamespace(get_depth_frame=lambda: frame)

        def stop(self):
            state.stopped += 1

    rs = type(sys)("pyrealsense2")
    rs.__version__ = "2.59.1"
    rs.context = lambda: SimpleNamespace(query_devices=lambda: [device])
    rs.config, rs.pipeline = Config, Pipeline
    for name in ("option", "camera_info", "stream", "format", "frame_metadata_value"):
        setattr(rs, name, _Names())
    return rs, state


D405_OPTIONS = {"global_time_enabled": (0, 1, 1), "visual_preset": (0, 7, 1),
                "depth_units": (1e-6, 0.01, 1e-6), "enable_auto_exposure": (0, 1, 1),
                "exposure": (1, 200000, 1)}


def _d405(options=D405_OPTIONS):
    return FakeDevice("Intel RealSense D405", "218622270001", "D400",
                      FakeSensor(options, [(848, 480, 90), (848, 480, 30), (1280, 720, 30)]))


def test_start_applies_the_settings_in_order_and_fills_info(monkeypatch):
    dev = _d405()
    rs, state = fake_sdk(dev, ["hardware_clock", "hardware_clock", "global_time", "global_time"])
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    cam = RealSenseCamera(RealSenseSettings(visual_preset="high_accuracy", exposure_us=3000.0))
    cam.start()
    assert state.config.device == "218622270001"
    assert state.config.stream == ("depth", 848, 480, "z16", 90)
    assert dev.sensor.set_log == [("global_time_enabled", 1.0), ("visual_preset", 3.0),
                                  ("depth_units", 1e-4), ("enable_auto_exposure", 0.0),
                                  ("exposure", 3000.0)]
    info = cam.info
    assert (info.model, info.serial, info.width, info.height, info.fps) == ("D405", "218622270001",
                                                                            848, 480, 90.0)
    assert info.K[0, 0] == 430.0 and info.depth_scale_m == 1e-4 and info.distortion == ()
    assert info.timestamp_source == "device" and cam.distortion_model == "brown_conrady"
    assert cam.read(1.0).counter == 3
    cam.stop()
    cam.stop()
    assert state.stopped == 1


def test_start_falls_back_to_arrival_when_global_time_never_engages(monkeypatch):
    rs, _ = fake_sdk(_d405(), ["system_time"] * 50)
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    cam = RealSenseCamera(RealSenseSettings(), warmup_s=0.0)
    cam.start()
    assert cam.info.timestamp_source == "arrival"
    frame = cam.read(1.0)
    assert frame.pc_t == frame.arrival_pc_t and cam.arrival_fallbacks == 0


def test_start_rejects_a_mode_the_device_lacks_before_streaming(monkeypatch):
    rs, state = fake_sdk(_d405(), [])
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    with pytest.raises(CameraError, match="does not offer 1280x720 at 90 fps.*1280x720 @ 30 fps"):
        RealSenseCamera(RealSenseSettings(width=1280, height=720, fps=90)).start()
    assert state.started == 0


def test_start_names_the_range_of_a_refused_option_and_releases_the_camera(monkeypatch):
    rs, state = fake_sdk(_d405(), ["global_time"])
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    cam = RealSenseCamera(RealSenseSettings(exposure_us=500000.0))
    with pytest.raises(CameraError, match=r"exposure_us = 500000 is outside .* \(1 to 200000, step 1\)"):
        cam.start()
    assert state.stopped == 1
    with pytest.raises(CameraError, match="only after start"):
        _ = cam.info


def test_sr300_fixed_depth_unit_is_read_not_set(monkeypatch):
    sensor = FakeSensor({"laser_power": (0, 16, 1), "visual_preset": (0, 10, 1)},
                        [(640, 480, 60)], fixed_scale=0.000124987)
    dev = FakeDevice("Intel RealSense SR300", "617204001", "SR300", sensor)
    rs, state = fake_sdk(dev, ["system_time"] * 5)
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)
    settings = dict(model="sr300", width=640, height=480, fps=60)
    cam = RealSenseCamera(RealSenseSettings(**settings, laser_power=16.0,
                                            visual_preset="short_range"), warmup_s=0.0)
    cam.start()
    assert sensor.set_log == [("visual_preset", 0.0), ("laser_power", 16.0)]
    assert cam.info.depth_scale_m == 0.000124987 and cam.info.timestamp_source == "arrival"
    cam.stop()
    with pytest.raises(CameraError, match=r"depth unit of .* is fixed: the device reports 0\.000124987 m"):
        RealSenseCamera(RealSenseSettings(**settings, depth_units_m=1e-4)).start()
    assert state.stopped == 2


# ---------------------------------------------------------------- the real SDK, no camera

def test_sdk_api_names_the_driver_uses():
    rs = pytest.importorskip("pyrealsense2")
    for name in ("global_time_enabled", "visual_preset", "depth_units", "exposure",
                 "enable_auto_exposure", "laser_power", "emitter_enabled"):
        assert hasattr(rs.option, name), name
    for name in ("frame_timestamp", "sensor_timestamp", "actual_exposure"):
        assert hasattr(rs.frame_metadata_value, name), name
    assert set(rs.timestamp_domain.__members__) >= {"global_time", "system_time", "hardware_clock"}
    for name in ("name", "serial_number", "product_line", "usb_type_descriptor", "firmware_version"):
        assert hasattr(rs.camera_info, name), name
    assert rs.format.z16.name == "z16"


def test_sdk_with_no_camera_reports_none_connected():
    rs = pytest.importorskip("pyrealsense2")
    if len(rs.context().query_devices()):
        pytest.skip("a RealSense camera is connected")
    with pytest.raises(CameraError) as err:
        RealSenseCamera(RealSenseSettings()).start()
    assert "no RealSense camera found (connected: none)" in str(err.value)
    assert "rs-enumerate-devices" in str(err.value)


# ---------------------------------------------------------------- contract: a real camera

@_REALSENSE
@pytest.mark.hardware
def test_contract_on_a_real_camera():
    """Run with a camera plugged in: CELLCTL_REALSENSE_MODEL (d405), CELLCTL_REALSENSE_SERIAL,
    CELLCTL_REALSENSE_MODE ("848x480x90") choose it."""
    rs = pytest.importorskip("pyrealsense2")
    if not len(rs.context().query_devices()):
        pytest.skip("no RealSense camera connected")
    w, h, fps = (int(v) for v in os.environ.get("CELLCTL_REALSENSE_MODE", "848x480x90").split("x"))
    settings = RealSenseSettings(model=os.environ.get("CELLCTL_REALSENSE_MODEL", "d405"),
                                 serial=os.environ.get("CELLCTL_REALSENSE_SERIAL"),
                                 width=w, height=h, fps=fps)
    cam = RealSenseCamera(settings)
    cam.start()
    try:
        assert isinstance(cam, DepthCamera)
        info = cam.info
        assert (info.width, info.height, info.fps) == (w, h, fps)
        assert info.K[0, 0] > 0 and 0 < info.K[0, 2] < w and 0 < info.K[1, 2] < h
        assert info.timestamp_source in ("device", "arrival")
        if settings.model == "d405":
            assert info.depth_scale_m == pytest.approx(1e-4, rel=1e-3)
        frames = [cam.read(1.0) for _ in range(3 * fps)]
    finally:
        cam.stop()
        cam.stop()
    counters = [f.counter for f in frames]
    assert counters == sorted(counters) and len(set(counters)) == len(counters)
    for f in frames:
        assert f.depth.dtype == np.uint16 and f.depth.shape == (h, w)
        assert f.depth.flags.owndata  # a copy, not a view of the SDK's buffer
        assert f.pc_t <= f.arrival_pc_t + 1e-3  # exposed before it arrived
        assert f.arrival_pc_t - f.pc_t < 0.5  # and not long before (exposure + USB + SDK queue)
    if info.timestamp_source == "device":
        pcs = [f.pc_t for f in frames]
        assert all(b > a for a, b in zip(pcs, pcs[1:], strict=False))
        periods = np.diff(pcs)
        assert np.median(periods) == pytest.approx(1.0 / fps, rel=0.1)
    assert np.count_nonzero(frames[-1].depth) > 0  # it sees something
    with pytest.raises(CameraError):
        cam.read(0.1)

