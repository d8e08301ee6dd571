"""Default settings shared by the nodes and the pure-numpy loop (one place for each number)."""

DEFAULT_ALPHA = 0.4             # 1/s, the paper's CBF gain for scenarios 1-3
DEFAULT_RATE_HZ = 1000.0        # Hz, plant (and control) rate
DEFAULT_VELOCITY_SCALE = 1e-3   # m/s: the QP is solved in mm/s so solver tolerances mean something
DEFAULT_CHECK_TOLERANCE = 1e-9  # m/s: every filter answer satisfies its constraints to this
