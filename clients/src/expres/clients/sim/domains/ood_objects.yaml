# The target with bowls of an unseen, wider and shallower shape and unseen colours ("stack bowls, unseen").
#
# Version 3 (2026-12-19): version 2's shift (archive/ood_objects@2.yaml) scaled by 0.25: every number
# it changes moved 0.25 of the way from target@2 (value = target + 0.25 * (v2 - target)); a field
# that is not a number (texture kind, shape variant) as in v2. Why: on v2 the base scored 4% over the
# five OOD variants against 31% on target, so no method could be told apart there. The scale is the
# one of {0.25, 0.5, 0.75} whose base count came closest to half the base's count on target for
# stack_bowls on the same layouts (ties: the milder), measured before any adaptation on it, on
# calibration layouts no report uses: `python scripts/calibrate_ood.py --episodes 30 --seed 300000`
# gave target@2 19/30; 0.25 -> 11/30, 0.5 -> 8/30, 0.75 -> 1/30.
name: ood_objects
version: 3
description: target, with wide shallow bowls in unseen colours (0.25 of version 2's shift)
extends: target
objects:
  bowl:
    colour: [0.725, 0.4375, 0.275]
    variant: wide
  small_bowl:
    colour: [0.3375, 0.4875, 0.8125]
    variant: wide
  large_bowl:
    colour: [0.7625, 0.7625, 0.3375]
    variant: wide
  gray_bowl:
    colour: [0.525, 0.52, 0.525]
    variant: wide
