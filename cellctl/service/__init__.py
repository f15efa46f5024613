"""The daemon: wiring of link, camera, profiler, controller and actuator; systemd; the control socket."""
