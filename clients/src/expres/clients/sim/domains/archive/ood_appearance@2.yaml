# Version 2 of `ood_appearance` (extends target@2); load it as `ood_appearance@2`.
# The target with a "Diet 7UP" can: silver body, green label ("move Diet 7UP").
name: ood_appearance
version: 2
description: target, with a silver Diet 7UP can instead of the green 7UP can
extends: target@2
objects:
  sevenup_can: {colour: [0.8, 0.82, 0.84], label_colour: [0.1, 0.55, 0.25]}
