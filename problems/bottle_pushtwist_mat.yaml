# Childproof bottle, push-twisting setting (paper Table "Push-Twisting Ablation", Sec. 7.1.2).
# The bottle starts on a high-friction rubber mat so the surface can fixture it. The robot
# may push-twist with a grasp, its palm, its fingertips, or a grasped pusher tool.
# Expected outcome: grasp and palm are feasible; the fingertips (a 1 cm patch) need
# ~4x the push of the palm to transmit the twist (0.4 N*m / (0.6 * 0.005 m * 0.6) = 222 N,
# beyond what the arm can push), so they fail unless friction is raised or the twist
# lowered; with grasp, palm and fingertips forbidden the pusher tool is used.
format: 1
name: bottle-pushtwist-mat
domain: bottle
description: Push-twist the cap open on a rubber mat; grasp, palm, fingertips or pusher.

robots:
  - name: left
    model: panda
    base: {xyz: [0.0, 0.0, 0.0]}
    finger_opening: 0.04                 # m per finger: fully open, so the palm can reach a cap
    grasp: {normal_force: 45, pad_radius: 0.01, mu: 0.6}   # reference: 40-50 N, 0.85-2 cm, 0.5-0.8
    contacts:
      palm:
        radius: 0.02                     # m: 0.4/(0.6*0.02*0.6) = 56 N of push transmits the twist
        mu: 0.6
        frame: panda_hand
        offset: [0.0, 0.0, 0.0584]
      fingertips:
        radius: 0.005                    # m: needs 222 N of push for the same twist: infeasible
        mu: 0.6
        frame: panda_hand
        offset: [0.0, 0.0, 0.1034]

surfaces:
  - name: table
    kind: table
    centre: [0.5, 0.0, 0.0]
    size: [1.4, 1.4]
    thickness: 0.05
    mu: 0.1                              # laminated table, as in the fixturing setting
  - name: red_mat
    kind: mat
    centre: [0.5, 0.0, 0.005]
    size: [0.25, 0.25]
    thickness: 0.005
    mu: 0.8                              # rubber: 28 N of push fixtures the bottle

objects:
  - name: bottle
    kind: bottle
    shape: {type: cylinder, radius: 0.03, height: 0.10}
    mass: 0.2
    pose: {xyz: [0.5, 0.0, 0.005]}
    on: red_mat
    grasps: [side]
  - name: cap
    kind: cap
    shape: {type: cylinder, radius: 0.032, height: 0.025}
    mass: 0.01
    attached: {to: bottle, pose: {xyz: [0.0, 0.0, 0.10]}}
    grasps: [top]
  - name: pusher
    kind: pusher
    shape: {type: cylinder, radius: 0.04, height: 0.12}
    mass: 0.15                           # kg: a plastic plunger with a rubber foot
    pose: {xyz: [0.45, 0.3, 0.0]}
    on: table
    grasps: [side]
    handle: {axis: z, start: 0.04, end: 0.12, width: 0.03}
    tip:                                 # the rubber foot: a 4 cm radius patch at the bottom
      point: [0.0, 0.0, 0.0]
      radius: 0.04
      mu: 0.9

task:
  goal: ["Uncapped cap bottle"]
  operations:
    push_twist:
      object: cap
      wrench: [0, 0, -10, 0, 0, 0.4]
      point: [0.0, 0.0, 0.025]
