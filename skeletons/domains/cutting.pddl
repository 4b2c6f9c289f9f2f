; Vegetable cutting (paper Table "cut"): press the held knife into the fixtured vegetable,
; then slice.
(define (domain cutting)
  (:requirements :strips :typing :negative-preconditions :existential-preconditions)
  (:types location robot rcontact gfamily - object item surface vise - location)
  (:predicates (sliced ?v - item))

  (:action slice_cut
    :parameters (?r - robot ?k - item ?v - item)
    :precondition (and (holding ?r ?k) (knife ?k) (vegetable ?v) (not (sliced ?v))
                       (secured ?v))
    :effect (sliced ?v)))
