# The target on a glossy white acrylic sheet ("push bowl, new background": specular reflections).
#
# Version 3 (2026-12-19): version 2's shift (archive/ood_reflective@2.yaml) scaled by 0.25: every number
# it changes moved 0.25 of the way from target@2 (value = target + 0.25 * (v2 - target)); a field
# that is not a number (texture kind, shape variant) as in v2. Why: on v2 the base scored 4% over the
# five OOD variants against 31% on target, so no method could be told apart there. The scale is the
# one of {0.25, 0.5, 0.75} whose base count came closest to half the base's count on target for
# push_bowl_to_glass on the same layouts (ties: the milder), measured before any adaptation on it, on
# calibration layouts no report uses: `python scripts/calibrate_ood.py --episodes 30 --seed 300000`
# gave target@2 9/30; 0.25 -> 4/30, 0.5 -> 1/30, 0.75 -> 0/30.
name: ood_reflective
version: 3
description: target, on a reflective white acrylic surface (0.25 of version 2's shift)
extends: target
table:
  colour: [0.4419, 0.3763, 0.3131]
  texture: plain
  reflectance: 0.0875
  specular: 0.2375
  shininess: 0.2625
