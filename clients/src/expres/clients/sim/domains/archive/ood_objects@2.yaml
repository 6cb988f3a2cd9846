# Version 2 of `ood_objects` (extends target@2); load it as `ood_objects@2`.
# The target with bowls of an unseen, wider and shallower shape and unseen colours ("stack bowls, unseen").
name: ood_objects
version: 2
description: target, with wide shallow bowls in unseen colours
extends: target@2
objects:
  bowl: {variant: wide, colour: [0.35, 0.7, 0.35]}
  small_bowl: {variant: wide, colour: [0.6, 0.3, 0.7]}
  large_bowl: {variant: wide, colour: [0.2, 0.65, 0.6]}
  gray_bowl: {variant: wide, colour: [0.45, 0.4, 0.36]}
