# Version 2 of `ood_size` (extends target@2); load it as `ood_size@2`.
# The target with a shorter, slimmer crisps can ("knock can, different size").
name: ood_size
version: 2
description: target, with a smaller pringles can
extends: target@2
objects:
  pringles_can: {size_scale: 0.8, height_scale: 0.8, colour: [0.15, 0.35, 0.75], label_colour: [0.95, 0.95, 0.95]}
