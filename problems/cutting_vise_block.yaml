# Vegetable cutting (paper Sec. 3.3 and Fig. "removeBlock"): a red block sits in the vise, so
# the vegetable cannot be placed there until the block is moved (a geometric fact, found by
# the non-overlap constraints, not a symbolic rule). The knife can be grasped on the side or
# the top of its handle. Hard food: 5 N downward press. Expected outcome: move the block,
# place the vegetable in the vise, close it, grasp the knife (a side grasp, or a top grasp
# close to the blade) and slice.
format: 1
name: cutting-vise-block
domain: cutting
description: Cut a cucumber fixtured in the vise after moving a block out of the vise.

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
  - name: block
    kind: block
    shape: {type: box, size: [0.05, 0.05, 0.05]}
    mass: 0.1
    pose: {xyz: [0.5, -0.25, 0.15], rpy: [0.0, 0.0, 1.5707963267948966]}  # faces the jaws
    on: vise
    grasps: [top]
  - name: cucumber
    kind: vegetable
    shape: {type: box, size: [0.16, 0.04, 0.04]}   # a cucumber approximated by its bounding box
    mass: 0.3
    pose: {xyz: [0.40, 0.35, 0.0]}
    on: table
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
    grasps: [side, top]
    handle: {axis: x, start: -0.13, end: -0.03, width: 0.02}  # 10 cm handle from the butt
    tip: {point: [0.03, 0.0, 0.0], radius: 0.005, mu: 0.3}  # cut point: 6-16 cm from any grasp

task:
  goal: ["Sliced cucumber"]
  operations:
    press:                               # paper Fig. 2c, stage 1: (0, 0, -f_z0, 0, 0, 0)
      object: cucumber
      wrench: [0, 0, -5, 0, 0, 0]        # hard food (cucumber): 5 N
      point: [0.0, 0.0, 0.04]            # top centre of the vegetable
    slice:                               # stage 2: (-f_x, 0, f_z1, 0, 0, 0)
      object: cucumber
      wrench: [-6, 0, -2, 0, 0, 0]       # 6 N drawn along the blade while keeping 2 N down
      point: [0.0, 0.0, 0.04]
