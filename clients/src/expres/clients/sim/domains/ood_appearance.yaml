# The target with a "Diet 7UP" can: silver body, green label ("move Diet 7UP").
#
# Version 3 (2026-12-19): version 2's shift (archive/ood_appearance@2.yaml) scaled by 0.5: every number
# it changes moved 0.5 of the way from target@2 (value = target + 0.5 * (v2 - target)); a field
# that is not a number (texture kind, shape variant) as in v2. Why: on v2 the base scored 4% over the
# five OOD variants against 31% on target, so no method could be told apart there. The scale is the
# one of {0.25, 0.5, 0.75} whose base count came closest to half the base's count on target for
# move_can_next_to_can on the same layouts (ties: the milder), measured before any adaptation on it, on
# calibration layouts no report uses: `python scripts/calibrate_ood.py --episodes 30 --seed 300000`
# gave target@2 2/30; 0.25 -> 8/30, 0.5 -> 5/30, 0.75 -> 6/30.
name: ood_appearance
version: 3
description: target, with a silver Diet 7UP can instead of the green 7UP can (0.5 of version 2's shift)
extends: target
objects:
  sevenup_can:
    colour: [0.45, 0.71, 0.52]
    label_colour: [0.525, 0.75, 0.6]
