# Childproof bottle, fixturing setting (paper Table "Fixturing Ablation", Sec. 7.1.1).
# The bottle stands on a low-friction table. A second arm is present, as are a
# high-friction rubber mat and a vise. Expected outcome (from the physics, not a hint):
# table fixturing is infeasible (too little friction even at the largest downward push
# the arm can exert), so the shortest feasible plan holds the bottle with the second arm.
format: 1
name: bottle-fixturing-two-arms
domain: bottle
description: Push-twist the cap open while the bottle is held still; second arm present.

robots:
  - &panda
    name: left
    model: panda
    base: {xyz: [0.0, 0.0, 0.0]}          # mounted at table height at the world origin
    finger_opening: 0.04                 # m per finger: fully open, so the palm can reach a cap
    grasp:                               # the Panda's parallel-jaw pads
      normal_force: 45                   # N per pad; reference code used 40-50 N
      pad_radius: 0.01                   # m; reference range 0.0085-0.02 m
      mu: 0.6                            # rubberised pads; reference range 0.5-0.8
    contacts:
      palm:                              # flat of the hand between the open fingers
        radius: 0.02                     # m: a 4 cm palm patch
        mu: 0.6
        frame: panda_hand
        offset: [0.0, 0.0, 0.0584]       # the finger base plane in the hand frame
      fingertips:                        # both closed fingertips pressing together
        radius: 0.005                    # m: a 1 cm patch, 4x smaller than the palm
        mu: 0.6
        frame: panda_hand
        offset: [0.0, 0.0, 0.1034]       # the Panda TCP
  - <<: *panda
    name: right
    base: {xyz: [1.0, 0.0, 0.0], rpy: [0.0, 0.0, 3.141592653589793]}  # facing the left arm

surfaces:
  - name: table
    kind: table
    centre: [0.5, 0.0, 0.0]
    size: [1.4, 1.4]
    thickness: 0.05
    mu: 0.1          # laminated table: resisting the 0.4 N*m twist needs a 222 N push (> ~110 N max)
  - name: red_mat
    kind: mat
    centre: [0.45, 0.3, 0.005]
    size: [0.2, 0.2]
    thickness: 0.005
    mu: 0.8          # rubber: 28 N of push fixtures the bottle against the twist

vises:
  - name: vise
    centre: [0.45, -0.3, 0.07]           # midpoint between the jaws; its floor is at z = 0.05
    jaw: {normal_force: 60, pad_radius: 0.015, mu: 0.6}   # reference vise force 60 N
    max_opening: 0.1
    jaw_height: 0.04

objects:
  - name: bottle
    kind: bottle
    shape: {type: cylinder, radius: 0.03, height: 0.10}
    mass: 0.2                            # kg: a half-full pill bottle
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
    push_twist:                          # paper Fig. 2a: (0, 0, -f_z, 0, 0, t_z) in the cap frame
      object: cap
      wrench: [0, 0, -10, 0, 0, 0.4]     # 10 N push, 0.4 N*m twist: a typical childproof cap
      point: [0.0, 0.0, 0.025]           # the top centre of the cap
  forbid: [contact_twist, tool_twist]    # this setting fixes the push-twist to a grasp (paper)
