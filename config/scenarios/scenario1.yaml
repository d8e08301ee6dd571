# Paper scenario 1 (Fig. 5a): a single tumor to remove; two of its marking points were placed
# inside its margin (unsafe). The CBF filter must keep the tip on or outside the margin sphere.
name: scenario1
description: "One tumor, two unsafe marking points inside its margin"
start: [0.0075, 0.0, 0.032]     # m, 4.5 mm outside the margin, beside marking point 0
speed: 0.002                    # m/s along the reference path
alpha: 0.4                      # 1/s, as in the paper
tumors:
  - name: target
    center: [0.0, 0.0, 0.032]   # m
    margin: 0.003               # m
    remove: true
    marking:
      count: 8                  # on a circle of radius margin + clearance = 3.5 mm
      clearance: 0.0005
      normal: [0.0, 0.0, 1.0]
      unsafe:                   # 2 mm from the centre: 1 mm inside the margin
        - {after: 1, point: [0.000765, 0.001848, 0.032]}
        - {after: 5, point: [-0.000765, -0.001848, 0.032]}
