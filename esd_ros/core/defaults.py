"""Default settings shared by the nodes and the pure-numpy loop (one place for each number)."""

DEFAULT_SCENARIO = 'scenario3'  # the bundled scenario a run uses when none is named

DEFAULT_ALPHA = 0.4             # 1/s, the paper's CBF gain for scenarios 1-3
DEFAULT_RATE_HZ = 1000.0        # Hz, plant (and control) rate
DEFAULT_VELOCITY_SCALE = 1e-3   # m/s: the QP is solved in mm/s so solver tolerances mean something
DEFAULT_CHECK_TOLERANCE = 1e-9  # m/s: every filter answer satisfies its constraints to this
DEFAULT_INPUT_TIMEOUT_S = 0.05  # s: an input older than this is stale (the stage's safe output)
# s: a node quiet for this long stops a launched graph: five input timeouts, so stalls the
# watchdogs absorb (the brake) do not, and a node plainly not running does (docs/launch.md)
DEFAULT_LIVENESS_TIMEOUT_S = 5 * DEFAULT_INPUT_TIMEOUT_S
ZERO_VELOCITY = (0.0, 0.0, 0.0)  # m/s (or joint units/s): what a stage commands to stop
