# Nut twisting (paper Sec. 3.2, Table "nut"): twist a nut on a bolt that stands in a beam.
# One arm, three weights (2.6, 3.5, 4.4 kg, paper Sec. 7.2.2) and a spanner. Expected outcome (from the physics): the twist
# (12.5 N*m about the vertical) exceeds what a finger grasp can exert, because with the hand
# over the nut the whole twist loads the wrist joint 7 (limit 12 N*m); through a spanner the
# hand pushes sideways on a lever instead. The beam alone slips on the bench, so the weight
# is carried onto the beam first to fixture it.
format: 1
name: nut-three-weights
domain: nut
description: Choose among three weights to fixture the beam (robust trade-off).

robots:
  - name: left
    model: panda
    base: {xyz: [0.0, 0.0, 0.0]}
    finger_opening: 0.04
    grasp: {normal_force: 45, pad_radius: 0.01, mu: 0.6}   # 2 pads x 0.6 x 45 N carry 54 N

surfaces:
  - name: table
    kind: table
    centre: [0.5, 0.0, 0.0]
    size: [1.4, 1.4]
    thickness: 0.05
    mu: 0.7          # rubber-topped bench: the bare beam resists 5.2 N*m; with 2.6 kg near the
                     # bolt 12.8 N*m (just enough), with 4.4 kg up to 18 N*m

objects:
  - name: beam
    kind: beam
    shape: {type: box, size: [1.0, 0.08, 0.04]}
    mass: 1.5                            # kg: an aluminium profile; alone it resists ~5.2 N*m
    pose: {xyz: [0.55, 0.0, 0.0], rpy: [0.0, 0.0, 1.5707963267948966]}
    on: table
    grasps: [top]                        # a second arm may hold it still
  - name: bolt
    kind: bolt
    shape: {type: cylinder, radius: 0.008, height: 0.05}
    mass: 0.05
    attached: {to: beam, pose: {xyz: [0.0, 0.0, 0.04]}}
  - name: nut
    kind: nut
    shape: {type: cylinder, radius: 0.012, height: 0.013}   # M16 nut, 24 mm across flats
    mass: 0.03
    attached: {to: bolt, pose: {xyz: [0.0, 0.0, 0.03]}}  # high on the bolt: fingers clear the beam
    grasps: [top]
  - name: weight_light
    kind: weight
    shape: {type: cylinder, radius: 0.035, height: 0.086}  # steel: 2.6 kg at 7850 kg/m^3
    mass: 2.6                            # fixtures the beam with little margin
    pose: {xyz: [0.30, 0.22, 0.0]}   # weights 20 cm apart: room for the hand
    on: table
    grasps: [side]
  - name: weight_medium
    kind: weight
    shape: {type: cylinder, radius: 0.035, height: 0.116}
    mass: 3.5                            # balances fixturing margin and grasp margin
    pose: {xyz: [0.30, 0.42, 0.0]}
    on: table
    grasps: [side]
  - name: weight_heavy
    kind: weight
    shape: {type: cylinder, radius: 0.035, height: 0.146}
    mass: 4.4                            # 43 N of weight against the grasp's 54 N of friction
    pose: {xyz: [0.30, 0.62, 0.0]}
    on: table
    grasps: [side]
  - name: stand
    kind: block
    shape: {type: box, size: [0.16, 0.05, 0.05]}  # a tool stand: the spanner is too flat to
    mass: 1.0                                     # pick off the table without the fingertips
    pose: {xyz: [0.32, -0.30, 0.0]}               # touching it
    on: table
    movable: false
  - name: spanner
    kind: spanner
    shape: {type: box, size: [0.25, 0.03, 0.01]}
    mass: 0.3
    pose: {xyz: [0.30, -0.30, 0.05]}
    on: stand
    grasps: [top, side]
    handle: {axis: x, start: -0.065, end: 0.125, width: 0.03}
    tip: {point: [-0.11, 0.0, 0.005], radius: 0.012, mu: 0.5}  # ring head; lever up to 0.23 m

task:
  goal: ["Twisted nut"]
  operations:
    twist:                               # paper Fig. 2b: (0, 0, 0, 0, 0, t_z) in the nut frame
      object: nut
      wrench: [0, 0, 0, 0, 0, 12.5]
