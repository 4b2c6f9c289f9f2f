; Nut twisting (paper Table "nut"): twist the nut with a grasp or a spanner while the beam
; holding its bolt is fixtured (second arm, or a weight carried onto it, or its own friction).
(define (domain nut)
  (:requirements :strips :typing :negative-preconditions :existential-preconditions)
  (:types location robot rcontact gfamily - object item surface vise - location)
  (:predicates (twisted ?n - item))

  (:action hand_twist
    :parameters (?r - robot ?n - item ?b - item ?g - gfamily)
    :precondition (and (handempty ?r) (nut ?n) (bolt ?b) (attached ?n ?b) (graspable ?n ?g)
                       (not (twisted ?n)) (secured ?b))
    :effect (twisted ?n))

  (:action tool_twist
    :parameters (?r - robot ?t - item ?n - item ?b - item)
    :precondition (and (holding ?r ?t) (spanner ?t) (nut ?n) (bolt ?b) (attached ?n ?b)
                       (not (twisted ?n)) (secured ?b))
    :effect (twisted ?n)))
