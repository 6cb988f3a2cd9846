# The target with a plaid cloth on the table ("place mug, new background" in the paper).
#
# Version 3 (2026-12-19): version 2's shift (archive/ood_background@2.yaml) scaled by 0.25: every number
# it changes moved 0.25 of the way from target@2 (value = target + 0.25 * (v2 - target)); a field
# that is not a number (texture kind, shape variant) as in v2. Why: on v2 the base scored 4% over the
# five OOD variants against 31% on target, so no method could be told apart there. The scale is the
# one of {0.25, 0.5, 0.75} whose base count came closest to half the base's count on target for
# place_mug_in_bowl on the same layouts (ties: the milder), measured before any adaptation on it, on
# calibration layouts no report uses: `python scripts/calibrate_ood.py --episodes 30 --seed 300000`
# gave target@2 2/30; 0.25 -> 0/30, 0.5 -> 0/30, 0.75 -> 0/30.
name: ood_background
version: 3
description: target, with a red-and-cream plaid table cloth (0.25 of version 2's shift)
extends: target
table:
  colour: [0.3494, 0.1763, 0.1131]
  texture: plaid
  texture_colour: [0.4838, 0.3962, 0.2913]
  texture_repeat: 5.75
