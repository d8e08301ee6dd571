# Scenario 2 of the paper (Fig. 5b). From the paper: two tumors in close proximity, one marking
# point of the target inside the margin of the tumor that must be preserved, alpha 0.4. Ours: every
# number below but alpha (1.5 mm between the margins, centres, start, speed, marking circle, the
# unsafe point's position; docs/fidelity.md).
name: scenario2
description: "Two close tumors, one marking point inside the preserved tumor's margin"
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
      unsafe:                   # 2.15 mm from the preserved tumor's centre (margin 2.5 mm)
        - {after: 1, point: [0.0008, 0.005, 0.032]}
  - name: preserved
    center: [0.0, 0.007, 0.032]
    margin: 0.0025
    remove: false
