; The pick-and-place core shared by every forceful-manipulation domain, plus the
; forceful-manipulation additions: vises, making and breaking contact, and fixturing.
; Read by lgpforce.logic, which merges core.pddl with one domain file. Action parameters
; after the constraint builder's own arguments are symbolic only (e.g. the support a pick
; lifts the object from).
(define (domain forceful-core)
  (:requirements :strips :typing :negative-preconditions :disjunctive-preconditions :equality
                 :existential-preconditions :derived-predicates)
  (:types location robot rcontact gfamily - object
          item surface vise - location)
  (:predicates
    (handempty ?r - robot)
    (holding ?r - robot ?o - item)
    (on ?o - item ?s - location)
    (attached ?o - item ?p - item)
    (movable ?o - item)
    (graspable ?o - item ?g - gfamily)
    (closed ?v - location)
    (clamped ?o - item ?v - vise)
    (has-contact ?r - robot ?c - rcontact)
    (pressing ?r - robot ?o - item)
    (weight ?o - item) (beam ?o - item) (pusher ?o - item) (spanner ?o - item)
    (knife ?o - item) (vegetable ?o - item) (cap ?o - item) (bottle ?o - item)
    (nut ?o - item) (bolt ?o - item)
    (placeable ?o - item ?s - location)
    (fixtured ?o - item)
    (secured ?o - item)
    (supports-something ?o - item))

  ; something rests on ?o: it cannot be picked from under it
  (:derived (supports-something ?o - item)
    (exists (?x - item) (on ?x ?o)))
  ; where an object may be put down: any surface or vise; a weight also on a beam
  (:derived (placeable ?o - item ?s - location)
    (or (exists (?t - surface) (= ?s ?t)) (exists (?v - vise) (= ?s ?v))
        (and (weight ?o) (beam ?s))))
  ; Fixtured = HoldingFixtured or ViseFixtured or WeightFixtured or SurfaceFixtured; the
  ; physics (limit surfaces, patch equilibrium, torques) is the NLP's to decide
  (:derived (fixtured ?o - item)
    (or (exists (?r - robot) (holding ?r ?o))
        (exists (?v - vise) (clamped ?o ?v))
        (exists (?w - item) (and (weight ?w) (on ?w ?o)))
        (exists (?s - surface) (on ?o ?s))))
  ; an object is secured when it, or what it is rigidly part of, is fixtured
  (:derived (secured ?o - item)
    (or (fixtured ?o) (exists (?p - item) (and (attached ?o ?p) (secured ?p)))))

  (:action pick
    :parameters (?r - robot ?o - item ?g - gfamily ?s - location)
    :precondition (and (handempty ?r) (movable ?o) (graspable ?o ?g) (on ?o ?s)
                       (not (closed ?s)) (not (supports-something ?o)))
    :effect (and (holding ?r ?o) (not (handempty ?r)) (not (on ?o ?s))))

  (:action place
    :parameters (?r - robot ?o - item ?s - location)
    :precondition (and (holding ?r ?o) (placeable ?o ?s) (not (closed ?s)))
    :effect (and (on ?o ?s) (handempty ?r) (not (holding ?r ?o))))

  (:action close_vise
    :parameters (?v - vise ?o - item)
    :precondition (and (on ?o ?v) (not (closed ?v)))
    :effect (and (closed ?v) (clamped ?o ?v)))

  (:action open_vise
    :parameters (?v - vise ?o - item)
    :precondition (clamped ?o ?v)
    :effect (and (not (closed ?v)) (not (clamped ?o ?v))))

  (:action pushin_rcontact
    :parameters (?r - robot ?c - rcontact ?o - item)
    :precondition (and (handempty ?r) (has-contact ?r ?c) (exists (?s - surface) (on ?o ?s)))
    :effect (and (pressing ?r ?o) (not (handempty ?r))))

  (:action pushout_rcontact
    :parameters (?r - robot ?c - rcontact ?o - item)
    :precondition (and (pressing ?r ?o) (has-contact ?r ?c))
    :effect (and (not (pressing ?r ?o)) (handempty ?r)))

  (:action pushin_tool
    :parameters (?r - robot ?t - item ?o - item)
    :precondition (and (holding ?r ?t) (pusher ?t) (exists (?s - surface) (on ?o ?s)))
    :effect (pressing ?r ?o))

  (:action pushout_tool
    :parameters (?r - robot ?t - item ?o - item)
    :precondition (and (holding ?r ?t) (pressing ?r ?o))
    :effect (not (pressing ?r ?o))))
