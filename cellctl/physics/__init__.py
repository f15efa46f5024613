"""The physics the fakes are built on: bead cross-sections (beads), the process that lays them
(process), the part as a height map (heightmap, scene), and what a depth camera makes of it:
exact ray casts (heightmap_render, depth_render), the sensor model (sensor_model) and the
stereo pair with its matcher (ir_image, stereo). It sits just below `devices` (the fakes use
it) and above `cellctl.link` (the jobs and motion it lays along); nothing here drives the
daemon, which is `cellctl.sim`'s work (docs/architecture.md)."""
