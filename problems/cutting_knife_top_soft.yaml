# Knife top grasps under the soft (3 N) press (paper Sec. 7.2.3, Fig. "robustKnife").
# The cucumber is already in the vise; the knife may only be grasped from the top, so the
# grasp must resist the press's torque about its pad normal by friction alone. Expected
# outcome: feasible only for grasps close enough to the blade (the lever to the cut point
# sets the torque); robust plans grasp closer to the blade.
format: 1
name: cutting-knife-top-soft
domain: cutting
description: Top-grasp the knife and cut with a 3 N press.

robots:
  - name: left
    model: panda
    base: {xyz: [0.0, 0.0, 0.0]}
    finger_opening: 0.04
    grasp:
      normal_force: 45                   # N per pad (reference 40-50 N)
      pad_radius: 0.01                   # m: torsion capacity 2 x 0.6 x 0.01 x 0.6 x 45 = 0.32 N*m
      mu: 0.6

surfaces:
  - name: table
    kind: table
    centre: [0.5, 0.0, 0.0]
    size: [1.4, 1.4]
    thickness: 0.05
    mu: 0.3          # wooden table: the cucumber alone would slide under the slice force

vises:
  - name: vise
    centre: [0.5, -0.25, 0.17]           # raised on a pedestal (floor at z = 0.15) so a side
                                         # grasp on the knife clears the table while cutting
    jaw: {normal_force: 60, pad_radius: 0.015, mu: 0.6}   # reference vise force 60 N
    max_opening: 0.1
    jaw_height: 0.04

objects:
  - name: cucumber
    kind: vegetable
    shape: {type: box, size: [0.16, 0.04, 0.04]}   # a cucumber approximated by its bounding box
    mass: 0.3
    pose: {xyz: [0.5, -0.25, 0.15]}
    on: vise                             # already in the (open) vise
    grasps: [top]
  - name: rack
    kind: block
    shape: {type: box, size: [0.05, 0.16, 0.12]}   # a stand under the blade; the handle overhangs
    mass: 1.0
    pose: {xyz: [0.55, 0.205, 0.0]}
    on: table
    movable: false
  - name: knife
    kind: knife
    shape: {type: box, size: [0.26, 0.02, 0.03]}   # x from the handle butt (-0.13) to the tip
    mass: 0.12
    com: [-0.02, 0.0, 0.015]             # a heavy steel blade keeps the centre of mass forward
    pose: {xyz: [0.55, 0.15, 0.12], rpy: [0.0, 0.0, 1.5707963267948966]}  # handle towards -y
    on: rack                             # raised 12 cm: room for the hand beside the handle
    grasps: [top]                        # the experiment restricts the knife to top grasps
    handle: {axis: x, start: -0.13, end: -0.03, width: 0.02}  # 10 cm handle from the butt
    tip: {point: [0.03, 0.0, 0.0], radius: 0.005, mu: 0.3}  # cut point: 6-16 cm from any grasp

task:
  goal: ["Sliced cucumber"]
  operations:
    press:                               # paper Fig. 2c, stage 1: (0, 0, -f_z0, 0, 0, 0)
      object: cucumber
      wrench: [0, 0, -3, 0, 0, 0]        # soft food: 3 N
      point: [0.0, 0.0, 0.04]            # top centre of the vegetable
    slice:                               # stage 2: (-f_x, 0, f_z1, 0, 0, 0)
      object: cucumber
      wrench: [-6, 0, -2, 0, 0, 0]       # 6 N drawn along the blade while keeping 2 N down
      point: [0.0, 0.0, 0.04]
