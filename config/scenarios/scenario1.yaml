# Scenario 1 of the paper (Fig. 5a). From the paper: a single tumor to remove, two of its marking
# points inside its margin (unsafe), alpha 0.4. Ours (the paper gives no numbers for them): the
# centre, margin, start, speed, the 8 marking points 0.5 mm outside the margin and where the unsafe
# points are (docs/fidelity.md). The CBF filter must keep the tip on or outside the margin sphere.
name: scenario1
description: "One tumor, two unsafe marking points inside its margin"
start: [0.0075, 0.0, 0.032]     # m, ours: 4.5 mm outside the margin, beside marking point 0
speed: 0.002                    # m/s along the reference path (ours)
alpha: 0.4                      # 1/s, the paper's (Fig. 6)
tumors:
  - name: target
    center: [0.0, 0.0, 0.032]   # m (ours)
    margin: 0.003               # m (ours)
    remove: true
    marking:
      count: 8                  # ours: on a circle of radius margin + clearance = 3.5 mm
      clearance: 0.0005
      normal: [0.0, 0.0, 1.0]
      unsafe:                   # two, as in the paper; ours: 2 mm from the centre, 1 mm inside
        - {after: 1, point: [0.000765, 0.001848, 0.032]}
        - {after: 5, point: [-0.000765, -0.001848, 0.032]}
