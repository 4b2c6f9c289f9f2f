# Childproof bottle, robust setting (paper Sec. 7.2.1, Fig. "robustMat"). The bottle starts
# on the table whose friction is just high enough for table fixturing to be feasible;
# a medium-friction blue mat and a high-friction red mat are within reach. Expected outcome:
# with no cost threshold the table (shortest plan) is used; as the threshold drops the plan
# moves the bottle to a mat, and at the tightest thresholds only to the red mat.
format: 1
name: bottle-robust-surfaces
domain: bottle
description: Fixture the bottle on the table, a blue mat or a red mat, robustly.

robots:
  - name: left
    model: panda
    base: {xyz: [0.0, 0.0, 0.0]}
    finger_opening: 0.04
    grasp: {normal_force: 45, pad_radius: 0.01, mu: 0.6}
    contacts:
      palm: {radius: 0.02, mu: 0.6, frame: panda_hand, offset: [0.0, 0.0, 0.0584]}

surfaces:
  - name: table
    kind: table
    centre: [0.5, 0.0, 0.0]
    size: [1.4, 1.4]
    thickness: 0.05
    mu: 0.2          # just feasible: certified cost ~1.1 nominally, never below 0.5
  - name: blue_mat
    kind: mat
    centre: [0.45, 0.3, 0.005]
    size: [0.2, 0.2]
    thickness: 0.005
    mu: 0.3          # medium: robust plans reach cost ~0.15, not below 0.1
  - name: red_mat
    kind: mat
    centre: [0.45, -0.3, 0.005]
    size: [0.2, 0.2]
    thickness: 0.005
    mu: 0.8          # high: certified cost ~0 at every margin

objects:
  - name: bottle
    kind: bottle
    shape: {type: cylinder, radius: 0.03, height: 0.10}
    mass: 0.2
    pose: {xyz: [0.5, 0.0, 0.0]}
    on: table
    grasps: [side]
  - name: cap
    kind: cap
    shape: {type: cylinder, radius: 0.032, height: 0.025}
    mass: 0.01
    attached: {to: bottle, pose: {xyz: [0.0, 0.0, 0.10]}}
    grasps: [top]

task:
  goal: ["Uncapped cap bottle"]
  operations:
    push_twist:
      object: cap
      wrench: [0, 0, -10, 0, 0, 0.4]
      point: [0.0, 0.0, 0.025]
  forbid: [grasp_twist]                  # push with the palm, so extra downward force is free

uncertainty:                             # the paper's appendix values
  friction: 0.1
  wrench_scale: [0.5, 1.5]
  frame_offset_grasp: 0.005
  frame_offset_other: 0.010
  samples: 2000
