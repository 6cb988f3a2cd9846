# The target with a shorter, slimmer crisps can ("knock can, different size").
#
# Version 3 (2026-12-19): version 2's shift (archive/ood_size@2.yaml) scaled by 0.5: every number
# it changes moved 0.5 of the way from target@2 (value = target + 0.5 * (v2 - target)); a field
# that is not a number (texture kind, shape variant) as in v2. Why: on v2 the base scored 4% over the
# five OOD variants against 31% on target, so no method could be told apart there. The scale is the
# one of {0.25, 0.5, 0.75} whose base count came closest to half the base's count on target for
# knock_over_can on the same layouts (ties: the milder), measured before any adaptation on it, on
# calibration layouts no report uses: `python scripts/calibrate_ood.py --episodes 30 --seed 300000`
# gave target@2 14/30; 0.25 -> 3/30, 0.5 -> 6/30, 0.75 -> 1/30.
name: ood_size
version: 3
description: target, with a smaller pringles can (0.5 of version 2's shift)
extends: target
objects:
  pringles_can:
    colour: [0.475, 0.225, 0.425]
    label_colour: [0.95, 0.9, 0.625]
    size_scale: 0.9
    height_scale: 0.9
