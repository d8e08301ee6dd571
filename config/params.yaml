# esd_ros node parameters (ROS 2 parameter file: `--ros-args --params-file config/params.yaml`).
# SI units throughout (REP 103). `esd sim` sets mode, use_sim_time, rate_hz and the scenario
# itself. Every node runs `realtime` by default (fixed-rate timers on its clock, wall time);
# lockstep is `-p mode:=lockstep -p use_sim_time:=true` on every node.
#
# realtime causal order of one period (phase = fraction of the period, on the clock's grid):
# endoscope_plant 0.0 -> planner 0.25 -> safety_filter 0.5 -> velocity_controller 0.75 -> plant.
# Runtime-settable (`ros2 param set`, checked by an on-set callback, used from the next tick):
# planner kp, safety_filter alpha, velocity_controller kd, every diagnostics_period.
# Blocks are keyed `/**/<node>` so they apply in any namespace (`-r __ns:=/arm1`, `esd launch
# --namespace`, PushRosNamespace): rcl matches a key against the fully qualified node name.
/**/planner:
  ros__parameters:
    scenario: scenario3         # file path or bundled name (scenario1..scenario4)
    kp: 2.0                     # 1/s, position feedback of the desired velocity (runtime)
    mode: realtime              # realtime or lockstep
    rate_hz: 1000.0             # Hz, realtime rate of the desired velocity
    phase: 0.25                 # fraction of the period where the timer ticks
    input_timeout: 0.05         # s, an older /ee_pose gives a zero desired velocity
    trail_period: 0.1           # s between tip trail updates on /markers
    trail_points: 600           # tip trail length on /markers
    reference: ''               # time or progress ('' = the scenario's, else time)
    diagnostics_period: 1.0     # s between /diagnostics reports

/**/safety_filter:
  ros__parameters:
    scenario: scenario3         # the filter loads its safe set from the file itself
    # alpha: 0.4                # 1/s, CBF gain (runtime, <= 15.9 at 1 kHz); default: scenario's
    velocity_scale: 0.001       # m/s, unit the QP is solved in (OSQP tolerances relative to it)
    check_tolerance: 1.0e-9     # m/s, largest constraint violation accepted from the solver
    solver: exact               # exact (active set, OSQP fallback), osqp or quadprog
    constraints: all            # QP rows: all enforced barriers, or the closest only
    issf_epsilon: 0.0           # s/m, robust ISSf term |grad h|^2/epsilon (0 = off)
    disturbance_margin: 0.0     # m/s, bounded-disturbance margin |grad h| * delta (0 = off)
    mode: realtime
    rate_hz: 1000.0             # Hz, realtime rate of the QP
    phase: 0.5
    input_timeout: 0.05         # s, an older /ee_pose or /desired_twist: zero velocity
    diagnostics_period: 1.0     # s

/**/velocity_controller:
  ros__parameters:
    # kd: [0.2, 4.5e-5, 1.2e-5] # N s/m, N m s/rad, N m s/rad (runtime; default: these, scaled
    #                           # down below 455 Hz for stability; bounds.py check_gains)
    mode: realtime
    rate_hz: 1000.0             # Hz, realtime rate of the effort commands
    phase: 0.75
    input_timeout: 0.05         # s, an older /safe_twist: brake (track zero velocity)
    latency_trace: ''           # CSV of every command sent, with its state's stamp ('' = off)
    diagnostics_period: 1.0     # s

/**/endoscope_plant:
  ros__parameters:
    scenario: scenario3         # the tip starts at the scenario's `start`
    mode: realtime              # realtime (timer) or lockstep (steps on each command)
    rate_hz: 1000.0             # Hz, integration and publication rate
    phase: 0.0
    input_timeout: 0.05         # s, an older /joint_command (receive time): the plant brakes
    duration: 0.0               # s; 0 = lockstep: the scenario's, realtime: until stopped
    autostart: true             # start once the loop (and the recorder) is connected
    wait_for_recorder: true     # autostart: also wait for a recorder on the per-tick topics
    wait_for_graph: true        # realtime: start once the loop is connected (false: at once)
    latency_trace: ''           # CSV of every command received, with its arrival ('' = off)
    reference: ''               # as the planner's: a progress run's default length is longer
    diagnostics_period: 1.0     # s

/**/recorder:
  ros__parameters:
    bag: ''                     # output directory, required (must not exist)
    compression: none           # none or zstd (MCAP chunk compression)
    queue_depth: 1000           # messages per topic subscription queue
    decimate_topics: ['']       # topics recorded at 1/decimation of their rate ('' = none)
    decimation: 1               # keep every N-th message of decimate_topics
