# Scenario 3 of the paper (Fig. 5c). From the paper: scenario 2 plus two unsafe marking points
# inside the target's own margin, alpha 0.4. Ours: every number below but alpha, as in scenario 2
# (docs/fidelity.md). The default scenario of `esd sim`.
name: scenario3
description: "Two close tumors, one unsafe point in the preserved margin, two in the target's"
start: [0.0075, 0.0, 0.032]
speed: 0.002
alpha: 0.4
tumors:
  - name: target
    center: [0.0, 0.0, 0.032]
    margin: 0.003
    remove: true
    marking:
      count: 8
      clearance: 0.0005
      normal: [0.0, 0.0, 1.0]
      unsafe:
        - {after: 1, point: [0.0008, 0.005, 0.032]}         # inside the preserved margin
        - {after: 4, point: [-0.001848, -0.000765, 0.032]}  # 1 mm inside the target margin
        - {after: 6, point: [0.000765, -0.001848, 0.032]}   # 1 mm inside the target margin
  - name: preserved
    center: [0.0, 0.007, 0.032]
    margin: 0.0025
    remove: false
