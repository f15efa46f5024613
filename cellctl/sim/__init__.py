"""The simulated cell: the daemon run against the fakes (cell, cell_process, closed_loop,
scenarios, capture_sim), and what it lays written down as the truth (laid). It sits above
`cellctl.service`, since it drives the daemon; the physics the fakes are built on is
`cellctl.physics`, below `devices`."""
