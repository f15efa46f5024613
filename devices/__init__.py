"""Device drivers and their fakes (camera, flow actuators, robot peer); see README.md."""
