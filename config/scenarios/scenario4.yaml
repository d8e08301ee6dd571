# Scenario 4 of the paper (Fig. 7). From the paper: scenario 3 with a depth constraint (once inside
# an outer sphere around the target, the tip must stay inside it, while still staying out of both
# margins) and alpha 1.5 for the narrower safe region. Ours: the sphere's radius, 4.5 mm, and
# every other number, as in scenario 3 (docs/fidelity.md).
name: scenario4
description: "Scenario 3 plus a depth shell around the target (alpha 1.5)"
start: [0.0075, 0.0, 0.032]
speed: 0.002
alpha: 1.5                      # 1/s, the paper's (Fig. 7)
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
        - {after: 1, point: [0.0008, 0.005, 0.032]}
        - {after: 4, point: [-0.001848, -0.000765, 0.032]}
        - {after: 6, point: [0.000765, -0.001848, 0.032]}
  - name: preserved
    center: [0.0, 0.007, 0.032]
    margin: 0.0025
    remove: false
depth:
  tumor: target
  radius: 0.0045                # m (ours; the paper gives no radius)
