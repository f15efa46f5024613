"""Every benchmark in turn; exit status 1 if any target is missed.
Run: make bench (or .venv/bin/python benchmarks/run_all.py)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import actuator_write  # noqa: E402
import asbuilt_map  # noqa: E402
import capture_positions  # noqa: E402
import clock_offset  # noqa: E402
import daemon_latency  # noqa: E402
import egm_link  # noqa: E402
import fake_camera_render  # noqa: E402
import fill_control  # noqa: E402
import fill_pairs  # noqa: E402
import fleet_sync  # noqa: E402
import flow_control  # noqa: E402
import layer_height  # noqa: E402
import mqtt_delivery  # noqa: E402
import opcua_changes  # noqa: E402
import profiler_speed  # noqa: E402
import robot_link  # noqa: E402
import rounded_beads  # noqa: E402
import sim_cell_calibrated  # noqa: E402
import simulated_cell  # noqa: E402
import stereo_calibration  # noqa: E402
import stereo_camera  # noqa: E402
import thesis_tables  # noqa: E402


def main() -> int:
    status = 0
    for module in (thesis_tables, rounded_beads, fill_pairs, profiler_speed, clock_offset,
                   robot_link, egm_link, capture_positions, fake_camera_render, stereo_camera,
                   stereo_calibration, actuator_write, flow_control, layer_height, fill_control,
                   daemon_latency, simulated_cell, sim_cell_calibrated, asbuilt_map, mqtt_delivery,
                   fleet_sync, opcua_changes):
        start = time.perf_counter()
        takes_argv = module in (daemon_latency, sim_cell_calibrated, egm_link, asbuilt_map,
                                 mqtt_delivery, opcua_changes)
        status |= module.main([]) if takes_argv else module.main()
        print(f"({module.__name__}: {time.perf_counter() - start:.0f} s)\n")
    return status


if __name__ == "__main__":
    raise SystemExit(main())
