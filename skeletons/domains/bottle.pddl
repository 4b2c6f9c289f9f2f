; Childproof bottle (paper appendix, Table "bottle"): push-twist the cap while the bottle is
; fixtured, through a grasp, a robot contact (palm, fingertips) or a pusher tool; then lift
; the cap off.
(define (domain bottle)
  (:requirements :strips :typing :negative-preconditions :existential-preconditions)
  (:types location robot rcontact gfamily - object item surface vise - location)
  (:predicates (twisted ?c - item) (uncapped ?c - item ?b - item))

  (:action grasp_twist
    :parameters (?r - robot ?c - item ?b - item ?g - gfamily)
    :precondition (and (handempty ?r) (cap ?c) (bottle ?b) (attached ?c ?b) (graspable ?c ?g)
                       (not (twisted ?c)) (secured ?b) (not (pressing ?r ?b)))
    :effect (twisted ?c))

  (:action contact_twist
    :parameters (?r - robot ?n - rcontact ?c - item ?b - item)
    :precondition (and (handempty ?r) (has-contact ?r ?n) (cap ?c) (bottle ?b) (attached ?c ?b)
                       (not (twisted ?c)) (secured ?b))
    :effect (twisted ?c))

  (:action tool_twist
    :parameters (?r - robot ?t - item ?c - item ?b - item)
    :precondition (and (holding ?r ?t) (pusher ?t) (cap ?c) (bottle ?b) (attached ?c ?b)
                       (not (twisted ?c)) (secured ?b))
    :effect (twisted ?c))

  (:action remove_cap
    :parameters (?r - robot ?c - item ?b - item ?g - gfamily)
    :precondition (and (handempty ?r) (twisted ?c) (attached ?c ?b) (graspable ?c ?g))
    :effect (and (holding ?r ?c) (not (handempty ?r)) (not (attached ?c ?b))
                 (uncapped ?c ?b))))
