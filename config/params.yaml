# esd_ros node parameters (ROS 2 parameter file: `--ros-args --params-file config/params.yaml`).
# SI units throughout (REP 103). `esd sim` sets mode, use_sim_time and the scenario itself.
planner:
  ros__parameters:
    scenario: scenario3         # file path or bundled name (scenario1..scenario4)
    kp: 2.0                     # 1/s, position feedback of the desired velocity
    diagnostics_period: 1.0     # s between /diagnostics reports

safety_filter:
  ros__parameters:
    scenario: scenario3         # the filter loads its safe set from the file itself
    # alpha: 0.4                # 1/s, CBF gain; default: the scenario's `alpha`
    velocity_scale: 0.001       # m/s, unit the QP is solved in (OSQP tolerances relative to it)
    check_tolerance: 1.0e-9     # m/s, largest constraint violation accepted from the solver
    diagnostics_period: 1.0     # s

velocity_controller:
  ros__parameters:
    kd: [0.2, 4.5e-5, 1.2e-5]   # N s/m (d1), N m s/rad (theta2), N m s/rad (theta3)
    diagnostics_period: 1.0     # s

endoscope_plant:
  ros__parameters:
    scenario: scenario3         # the tip starts at the scenario's `start`
    mode: realtime              # realtime (wall-clock timer) or lockstep (steps on each command)
    rate_hz: 1000.0             # Hz, integration and publication rate
    duration: 0.0               # s, lockstep run length; 0 = the scenario's
    autostart: true             # lockstep: start once the control loop is connected
    diagnostics_period: 1.0     # s

recorder:
  ros__parameters:
    bag: ''                     # output directory, required (must not exist)
    compression: none           # none or zstd (MCAP chunk compression)
    queue_depth: 1000           # messages per topic subscription queue
    decimate_topics: ['']       # topics recorded at 1/decimation of their rate ('' = none)
    decimation: 1               # keep every N-th message of decimate_topics
    flush_period: 0.25          # s (wall): the most a SIGKILL can lose of the recording
