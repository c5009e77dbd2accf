"""The physics and the geometry: the signal model (the paper's eqs. 1-3), RIS layouts, the exact
optimum, scan positions and trajectories. Pure numpy, no I/O."""
